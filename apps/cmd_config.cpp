// covar config show CONFIG [key=value ...]: the resolved config, validated.
#include <fmt/format.h>

#include <cstdio>
#include <filesystem>

#include "apps/commands.h"
#include "core/config_file.h"
#include "trainer/run_config.h"

namespace covar::cli {

void add_config_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("config", "Show a resolved config (config show CONFIG [key=value ...])");
  cmd->require_subcommand(1);
  auto* show = cmd->add_subcommand("show", "Print the fully resolved config (base files, overrides)");
  auto path = std::make_shared<std::string>();
  auto overrides = std::make_shared<std::vector<std::string>>();
  show->add_option("config", *path, "Run config (TOML)")->required();
  show->add_option("overrides", *overrides, "key=value overrides");
  show->callback([path, overrides] {
    const RunConfig rc = load_run_config(*path, *overrides);  // validates every section
    std::fputs(to_toml_string(rc.resolved).c_str(), stdout);
    // The paths a run will read, as it will resolve them (from the current directory), so a
    // user sees where a downloaded config points before training reads it.
    namespace fs = std::filesystem;
    auto show_path = [](const char* key, const std::string& p) {
      if (p.empty()) return;
      std::error_code ec;
      const fs::path abs = fs::weakly_canonical(fs::absolute(p), ec);
      const fs::file_status st = fs::status(abs, ec);
      const char* what = fs::is_directory(st) ? "a directory" : fs::exists(st) ? "a file" : "missing";
      std::fputs(fmt::format("# {} resolves to {} ({})\n", key, abs.string(), what).c_str(), stdout);
    };
    show_path("data.path", rc.data.path);
    show_path("data.text_embeddings", rc.data.text_embeddings);
    show_path("init.from", rc.init.from);
  });
}

}  // namespace covar::cli
