// Glob patterns on parameter names (optimizer groups, init.from allow-lists).
// `*` matches any run of characters, dots included (`video.*` matches every video tensor);
// `?` matches one character; everything else matches itself. The whole name must match.
#pragma once

#include <string>
#include <string_view>
#include <vector>

namespace covar {

bool glob_match(std::string_view pattern, std::string_view name);
// True when any pattern matches.
bool glob_match_any(const std::vector<std::string>& patterns, std::string_view name);

}  // namespace covar
