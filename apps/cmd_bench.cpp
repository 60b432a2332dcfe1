#include "apps/commands.h"

namespace covar::cli {

void add_bench_command(CLI::App& app) {
  add_pending(app, "bench", "Measure GEMM peak, training step and sampling speed", "9");
}

}  // namespace covar::cli
