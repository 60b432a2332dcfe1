#include "core/fingerprint.h"

#include <fmt/format.h>

#include <map>
#include <vector>

namespace covar {

namespace {
std::vector<std::pair<std::string, std::string>> fields(std::string_view s) {
  std::vector<std::pair<std::string, std::string>> out;
  while (!s.empty()) {
    const size_t nl = s.find('\n');
    std::string_view line = s.substr(0, nl);
    s = nl == std::string_view::npos ? std::string_view{} : s.substr(nl + 1);
    if (line.empty()) continue;
    const size_t eq = line.find('=');
    if (eq == std::string_view::npos)
      out.emplace_back(std::string(line), "");
    else
      out.emplace_back(std::string(line.substr(0, eq)), std::string(line.substr(eq + 1)));
  }
  return out;
}
}  // namespace

std::string fingerprint_difference(std::string_view ours, std::string_view theirs) {
  if (ours == theirs) return {};
  const auto a = fields(ours), b = fields(theirs);
  std::map<std::string, std::string> bm(b.begin(), b.end());
  std::string out;
  auto add = [&](const std::string& k, std::string_view x, std::string_view y) {
    if (!out.empty()) out += "; ";
    out += fmt::format("{} {} vs {}", k, x.empty() ? "(none)" : x, y.empty() ? "(none)" : y);
  };
  for (const auto& [k, v] : a) {
    auto it = bm.find(k);
    const std::string theirs_v = it == bm.end() ? "" : it->second;
    if (theirs_v != v) add(k, v, theirs_v);
    if (it != bm.end()) bm.erase(it);
  }
  for (const auto& [k, v] : b)
    if (bm.count(k)) add(k, "", v);
  return out.empty() ? "the fingerprints differ in form" : out;
}

}  // namespace covar
