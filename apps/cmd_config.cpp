// covar config show CONFIG [key=value ...]: the resolved config, validated.
#include <cstdio>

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
  });
}

}  // namespace covar::cli
