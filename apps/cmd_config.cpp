#include "apps/commands.h"

namespace covar::cli {

void add_config_command(CLI::App& app) {
  add_pending(app, "config", "Show a resolved config (config show CONFIG [key=value ...])", "7");
}

}  // namespace covar::cli
