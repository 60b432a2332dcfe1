#include "apps/commands.h"

namespace covar::cli {

void add_sweep_command(CLI::App& app) {
  add_pending(app, "sweep", "Run a hyperparameter sweep from a sweep config", "8");
}

}  // namespace covar::cli
