// covar report RUN_DIR|SWEEP_DIR [--out FILE.html]: a self-contained HTML page (docs/report.md).
#include <cstdio>

#include "apps/commands.h"
#include "report/report.h"

namespace covar::cli {

void add_report_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("report", "Write a self-contained HTML page for a run or sweep");
  auto dir = std::make_shared<std::string>();
  auto out = std::make_shared<std::string>();
  cmd->add_option("dir", *dir, "Run directory, or sweep directory (has trials.jsonl)")->required();
  cmd->add_option("--out", *out, "Output file (default DIR/report.html)");
  cmd->callback([dir, out] {
    const auto written = write_report(*dir, *out);
    std::printf("%s\n", written.string().c_str());
  });
}

}  // namespace covar::cli
