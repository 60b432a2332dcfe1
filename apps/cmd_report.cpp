#include "apps/commands.h"

namespace covar::cli {

void add_report_command(CLI::App& app) {
  add_pending(app, "report", "Write a self-contained HTML page for a run or sweep", "10");
}

}  // namespace covar::cli
