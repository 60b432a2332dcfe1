// covar: the one binary. A thin entry point: each subcommand (cmd_*.cpp) parses its flags and
// calls into trainer/, worker/, data/, checkpoints/ or model/.
#include <unistd.h>

#include <cerrno>
#include <climits>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>

#include "apps/build_info.h"
#include "apps/commands.h"
#include "core/error.h"

#ifndef COVAR_BENCH_BINARY
namespace {
// `covar bench ...` is `covar-bench bench ...`: the binary next to this one whose allocation
// counter (apps/alloc_count.cpp) measures allocations per step. Returns only on failure.
int run_bench_binary(char** argv) {
  char self[PATH_MAX];
  const ssize_t n = ::readlink("/proc/self/exe", self, sizeof self - 1);
  if (n <= 0) {
    std::fprintf(stderr, "covar: bench: cannot find this binary (/proc/self/exe)\n");
    return 1;
  }
  std::string bench(self, size_t(n));
  bench = bench.substr(0, bench.rfind('/') + 1) + "covar-bench";
  ::execv(bench.c_str(), argv);
  std::fprintf(stderr, "covar: bench: cannot run %s: %s\n", bench.c_str(), std::strerror(errno));
  return 1;
}
}  // namespace
#endif

int main(int argc, char** argv) {
  using namespace covar::cli;
#ifndef COVAR_BENCH_BINARY
  if (argc > 1 && std::strcmp(argv[1], "bench") == 0) return run_bench_binary(argv);
#endif
  CLI::App app{"covar: video-action co-generation (CoVAR) training on CPU workers over Cyclone DDS"};
  app.require_subcommand(1);
  app.set_version_flag("--version", covar::cli::build_summary());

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
