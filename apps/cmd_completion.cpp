// covar completion bash: prints the bash completion script (apps/completion.h).
#include <cstdio>

#include "apps/commands.h"
#include "apps/completion.h"

namespace covar::cli {

void add_completion_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("completion", "Print the bash completion script (docs/building.md)");
  auto shell = std::make_shared<std::string>();
  cmd->add_option("shell", *shell, "The shell")->required()->check(CLI::IsMember({"bash"}));
  // The root app outlives parsing (main owns it), so the callback may walk it; the callback owns
  // the option's storage.
  cmd->callback([&app, shell] { std::fputs(bash_completion(app, "covar").c_str(), stdout); });
}

}  // namespace covar::cli
