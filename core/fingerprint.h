// A build fingerprint: what decides whether two covar processes compute bit for bit the same
// (docs/multihost.md, "Same build"). Lines "key=value", in a fixed order; apps/build_info.cpp
// makes this binary's. comm/ only carries and compares them.
#pragma once

#include <string>
#include <string_view>

namespace covar {

// "" when the two are the same; else one line naming every field that differs, ours first:
// "commit 03683a2c1f2e vs 1a2b3c4d5e6f; isa x86-64-v4 vs x86-64-v3".
std::string fingerprint_difference(std::string_view ours, std::string_view theirs);

}  // namespace covar
