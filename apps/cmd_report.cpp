// covar report RUN_DIR|SWEEP_DIR [--out FILE.html]
// covar report RUN_A RUN_B ... --out FILE.html: a self-contained HTML page (docs/report.md).
#include <cstdio>

#include "apps/commands.h"
#include "report/report.h"

namespace covar::cli {

void add_report_command(CLI::App& app) {
  auto* cmd =
      app.add_subcommand("report", "Write a self-contained HTML page for a run, a sweep, or several runs side by side");
  auto dirs = std::make_shared<std::vector<std::string>>();
  auto out = std::make_shared<std::string>();
  cmd->add_option("dirs", *dirs,
                  "Run directory, sweep directory (has trials.jsonl), or several run directories to compare")
      ->required();
  cmd->add_option("--out", *out, "Output file (default DIR/report.html; required when comparing runs)");
  cmd->callback([dirs, out] {
    const auto written = write_report(std::vector<std::filesystem::path>(dirs->begin(), dirs->end()), *out);
    std::printf("%s\n", written.string().c_str());
  });
}

}  // namespace covar::cli
