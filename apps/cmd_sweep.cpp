// covar sweep SWEEP_CONFIG [--parallel P] [--resume] [--run-dir DIR] [--dry-run]   (docs/sweeps.md)
#include <unistd.h>

#include <climits>
#include <memory>

#include "apps/commands.h"
#include "sweep/sweep.h"

namespace covar::cli {

void add_sweep_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("sweep", "Run a hyperparameter sweep from a sweep config (grid, random, NLopt)");
  auto o = std::make_shared<sweep::SweepOptions>();
  config_arg(cmd->add_option("sweep_config", o->sweep_file, "Sweep file (TOML, docs/sweeps.md)"))->required();
  cmd->add_option("--parallel", o->parallel, "Trials at once (grid and random; capped by the cores)")
      ->capture_default_str()
      ->check(CLI::Range(1, 1024));
  cmd->add_flag("--resume", o->resume, "Continue the sweep in its directory (re-running does the same)");
  cmd->add_option("--run-dir", o->run_dir, "Sweep directory (default runs/<name>)");
  cmd->add_flag("--dry-run", o->dry_run, "List the trials (each config checked) and run nothing");
  cmd->callback([o] {
    char buf[PATH_MAX];
    const ssize_t n = ::readlink("/proc/self/exe", buf, sizeof buf - 1);
    o->covar_binary = n > 0 ? std::string(buf, size_t(n)) : std::string("covar");
    const int code = sweep::run_sweep(*o);
    if (code != 0) std::exit(code);
  });
}

}  // namespace covar::cli
