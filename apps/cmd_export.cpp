// covar export RUN_DIR|CHECKPOINT --out DIR: the policy bundle (trainer/bundle.h, docs/export.md).
#include <fmt/format.h>

#include <cstdio>

#include "apps/commands.h"
#include "trainer/bundle.h"

namespace covar::cli {

void add_export_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("export", "Write a policy bundle: what inference needs, no dataset");
  struct Opts {
    std::string path, out;
  };
  auto o = std::make_shared<Opts>();
  cmd->add_option("run", o->path, "Run directory or checkpoint directory")->required();
  cmd->add_option("--out", o->out, "The bundle directory to create (must not exist)")->required();
  cmd->callback([o] {
    const ExportSummary s = export_bundle(o->path, o->out);
    std::printf("exported step %lld (%s, %s weights, weights_hash %016llx) to %s\n", static_cast<long long>(s.step),
                s.stage.c_str(), s.weights.weights.c_str(), static_cast<unsigned long long>(s.weights.hash),
                o->out.c_str());
    for (const auto& [name, bytes] : s.files)
      std::printf("  %-28s %llu bytes\n", name.c_str(), static_cast<unsigned long long>(bytes));
  });
}

}  // namespace covar::cli
