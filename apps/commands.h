// Each subcommand lives in its own cmd_*.cpp and registers itself on the app.
#pragma once

#include <CLI/CLI.hpp>

#include <string>

namespace covar::cli {

void add_train_command(CLI::App& app);       // cmd_train.cpp
void add_worker_command(CLI::App& app);      // cmd_train.cpp
void add_sweep_command(CLI::App& app);       // cmd_sweep.cpp
void add_eval_command(CLI::App& app);        // cmd_eval.cpp (eval and sample)
void add_sample_command(CLI::App& app);      // cmd_eval.cpp
void add_export_command(CLI::App& app);      // cmd_export.cpp
void add_data_command(CLI::App& app);        // cmd_data.cpp
void add_config_command(CLI::App& app);      // cmd_config.cpp
void add_ckpt_command(CLI::App& app);        // cmd_ckpt.cpp
void add_plan_command(CLI::App& app);        // cmd_plan.cpp
void add_bench_command(CLI::App& app);       // cmd_bench.cpp
void add_report_command(CLI::App& app);      // cmd_report.cpp
void add_completion_command(CLI::App& app);  // cmd_completion.cpp (walks everything added before it)

// Type names the completion script reads (apps/completion.cpp) besides CLI11's own: an argument
// of type TOML completes *.toml files, KEY=VALUE completes nothing; other TEXT arguments complete
// paths. They show in --help too ("config TOML REQUIRED").
inline constexpr const char* kConfigType = "TOML";
inline CLI::Option* config_arg(CLI::Option* o) {
  return o->type_name(kConfigType);
}
inline CLI::Option* overrides_arg(CLI::Option* o) {
  return o->type_name("KEY=VALUE");
}

}  // namespace covar::cli
