#include "apps/commands.h"

namespace covar::cli {

void add_plan_command(CLI::App& app) {
  add_pending(app, "plan", "Parameters, FLOPs, memory and traffic per step of a config", "3");
}

}  // namespace covar::cli
