#include "apps/commands.h"

namespace covar::cli {

void add_train_command(CLI::App& app) {
  add_pending(app, "train", "Train a config: coordinator plus N local workers", "6/7");
}

void add_worker_command(CLI::App& app) {
  add_pending(app, "worker", "Join a running training run as a worker", "6");
}

}  // namespace covar::cli
