// The config loader (core/config_file.cpp): the input up to the first NUL byte is a config file,
// each further NUL-separated part (at most four) a `key=value` override. What loads must print
// (`covar config show`, runs/NAME/config.toml) as TOML that loads again to the same values.
#include <fstream>

#include "core/config_file.h"
#include "fuzz.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace covar;
  const std::vector<std::string> parts = fuzz::split_at_nul(data, size, 4);
  const std::string path = (fuzz::scratch_dir() / "run.toml").string();
  std::ofstream(path, std::ios::binary | std::ios::trunc) << parts[0];
  const std::vector<std::string> overrides(parts.begin() + 1, parts.end());
  fuzz::expect_covar_error_or_success([&] {
    const toml::table t = load_config_file(path, overrides);
    const std::string shown = to_toml_string(t);
    toml::table again;
    try {
      again = toml::parse(shown, std::string("shown"));
    } catch (const toml::parse_error& e) {
      std::fprintf(stderr, "shown config does not parse: %s\n%s\n", e.what(), shown.c_str());
      __builtin_trap();  // what covar wrote, covar cannot read
    }
    if (const auto diff = config_differences(t, again); !diff.empty()) {
      std::fprintf(stderr, "shown config loads differently at '%s':\n%s\n", diff[0].c_str(), shown.c_str());
      __builtin_trap();
    }
  });
  std::filesystem::remove(path);
  return 0;
}
