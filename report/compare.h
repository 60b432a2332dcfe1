// Several runs side by side (`covar report RUN_A RUN_B ... --out FILE.html`, docs/report.md):
// which config keys tell the runs apart, for the legend of the overlaid curves and the runs table.
#pragma once

#include <filesystem>
#include <map>
#include <string>
#include <vector>

namespace covar::report {

struct ConfigDiff {
  std::vector<std::string> keys;                 // sorted dotted keys (core/config_file.h flatten_config)
  std::vector<std::vector<std::string>> values;  // [run][key]: TOML text (reals shortest), "unset" when absent
};

// The keys in which the runs' configs differ (core differing_keys) and each run's values. configs
// are each run's config.toml flattened; roots the run directories: a value naming a path inside a
// run's own directory (`data.path` of a run that generated its data) is compared as `RUN/...`,
// so it does not tell runs apart. `name` is left out: the legend names the run already.
ConfigDiff diff_run_configs(std::vector<std::map<std::string, std::string>> configs,
                            const std::vector<std::filesystem::path>& roots);

// "a: model.patch=8, seed=1"; just "a" when the runs do not differ.
std::string run_label(const std::string& name, const ConfigDiff& diff, size_t run);

// Names for the runs' legend: each directory's name, or the path as given where two share a name.
std::vector<std::string> run_names(const std::vector<std::filesystem::path>& dirs);

}  // namespace covar::report
