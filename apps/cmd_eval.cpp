#include "apps/commands.h"

namespace covar::cli {

void add_eval_command(CLI::App& app) {
  add_pending(app, "eval", "Evaluate a run or checkpoint (video metrics, action error, success)", "7");
}

void add_sample_command(CLI::App& app) {
  add_pending(app, "sample", "Generate a clip and actions for an instruction", "7");
}

}  // namespace covar::cli
