// covar: the one binary. A thin entry point: each subcommand (cmd_*.cpp) parses its flags and
// calls into trainer/, worker/, data/, checkpoints/ or model/.
#include <cstdio>
#include <cstdlib>

#include "apps/commands.h"
#include "core/error.h"

int main(int argc, char** argv) {
  using namespace covar::cli;
  CLI::App app{"covar: video-action co-generation (CoVAR) training on CPU workers over Cyclone DDS"};
  app.require_subcommand(1);
  app.set_version_flag("--version", "covar 0.1.0");

  add_train_command(app);
  add_worker_command(app);
  add_sweep_command(app);
  add_eval_command(app);
  add_sample_command(app);
  add_export_command(app);
  add_data_command(app);
  add_config_command(app);
  add_ckpt_command(app);
  add_plan_command(app);
  add_bench_command(app);
  add_report_command(app);
  add_completion_command(app);

  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  } catch (const covar::Error& e) {
    std::fprintf(stderr, "covar: %s\n", e.what());
    return 1;
  }
  return 0;
}
