#include "apps/commands.h"

namespace covar::cli {

void add_data_command(CLI::App& app) {
  add_pending(app, "data", "Generate or inspect datasets (data generate | inspect | preview)", "4");
}

}  // namespace covar::cli
