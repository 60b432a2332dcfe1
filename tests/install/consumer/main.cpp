// Counts a shipped config's parameters with covar's libraries and with the installed `covar plan`;
// prints both and exits non-zero unless they agree.
#include <cstdio>
#include <string>

#include "core/error.h"
#include "model/plan.h"
#include "trainer/run_config.h"

int main() {
  const std::string config = std::string(COVAR_CONFIGS) + "/tiny.toml";
  long long library = 0;
  try {
    const covar::RunConfig rc = covar::load_run_config(config);
    library = covar::plan_model(rc.model, &rc.refine).total_params;
  } catch (const covar::Error& e) {
    std::fprintf(stderr, "consumer: %s\n", e.what());
    return 1;
  }
  const std::string cmd = std::string(COVAR_EXE) + " plan " + config;
  FILE* p = popen(cmd.c_str(), "r");
  if (!p) return 1;
  long long binary = -1;
  char line[512];
  while (std::fgets(line, sizeof line, p)) std::sscanf(line, "  total %lld", &binary);
  if (pclose(p) != 0) {
    std::fprintf(stderr, "consumer: %s failed\n", cmd.c_str());
    return 1;
  }
  std::printf("consumer: %s has %lld parameters (library), %lld (covar plan)\n", config.c_str(), library, binary);
  return library == binary && library > 0 ? 0 : 1;
}
