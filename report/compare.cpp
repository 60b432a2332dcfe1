#include "report/compare.h"

#include <fmt/format.h>

#include <charconv>

#include "core/config_file.h"
#include "core/error.h"

namespace covar::report {

namespace fs = std::filesystem;

namespace {
// config.toml spells reals with 17 significant digits (0.00050000000000000001); people read the
// shortest text that is the same double (0.0005).
std::string shortest(const std::string& v) {
  if (v.find_first_of(".eE") == std::string::npos || v.find_first_not_of("0123456789+-.eE") != std::string::npos)
    return v;
  double d = 0;
  const auto r = std::from_chars(v.data(), v.data() + v.size(), d);
  if (r.ec != std::errc() || r.ptr != v.data() + v.size()) return v;
  return fmt::format("{}", d);  // shortest round trip, fixed where that is no longer (0.0005, 1e-05)
}
}  // namespace

ConfigDiff diff_run_configs(std::vector<std::map<std::string, std::string>> configs,
                            const std::vector<fs::path>& roots) {
  COVAR_ASSERT(configs.size() == roots.size());
  for (size_t r = 0; r < configs.size(); ++r) {
    configs[r].erase("name");
    const std::string root = fs::absolute(roots[r]).lexically_normal().generic_string();
    const std::string dir = root.back() == '/' ? root : root + "/";
    for (auto& [k, v] : configs[r]) {
      // TOML text of a string: 'PATH' or "PATH"; the run's own directory becomes RUN.
      if (v.size() < 2 || (v[0] != '\'' && v[0] != '"')) continue;
      const std::string body = v.substr(1, v.size() - 2);
      if (body.rfind(dir, 0) == 0)
        v = v[0] + ("RUN/" + body.substr(dir.size())) + v[0];
      else if (body + "/" == dir)
        v = v[0] + std::string("RUN") + v[0];
    }
  }
  ConfigDiff d;
  d.keys = differing_keys(configs);
  for (const auto& c : configs) {
    std::vector<std::string> vals;
    for (const auto& k : d.keys) {
      const auto it = c.find(k);
      vals.push_back(it == c.end() ? "unset" : shortest(it->second));
    }
    d.values.push_back(std::move(vals));
  }
  return d;
}

std::string run_label(const std::string& name, const ConfigDiff& diff, size_t run) {
  std::string o = name;
  for (size_t i = 0; i < diff.keys.size(); ++i) o += (i == 0 ? ": " : ", ") + diff.keys[i] + "=" + diff.values[run][i];
  return o;
}

std::vector<std::string> run_names(const std::vector<fs::path>& dirs) {
  std::vector<std::string> names;
  for (const auto& d : dirs) {
    std::string n = fs::absolute(d).lexically_normal().filename().string();
    if (n.empty()) n = fs::absolute(d).lexically_normal().parent_path().filename().string();
    names.push_back(n);
  }
  std::vector<std::string> out = names;
  for (size_t i = 0; i < names.size(); ++i)
    for (size_t j = 0; j < names.size(); ++j)
      if (i != j && names[i] == names[j]) out[i] = dirs[i].generic_string();
  return out;
}

}  // namespace covar::report
