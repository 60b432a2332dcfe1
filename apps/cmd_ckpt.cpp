#include "apps/commands.h"

namespace covar::cli {

void add_ckpt_command(CLI::App& app) {
  add_pending(app, "ckpt", "Inspect a checkpoint (ckpt inspect PATH)", "5");
}

}  // namespace covar::cli
