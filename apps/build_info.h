// This binary's build fingerprint (core/fingerprint.h): version, commit, compiler, flags,
// instruction-set level, Eigen. Compiled with covar's flags, so the ISA macros are the kernels'.
#pragma once

#include <string>

namespace covar::cli {

// "key=value" lines: version, commit, compiler, flags, isa, eigen.
std::string build_fingerprint();
// One line of it for `covar --version`.
std::string build_summary();

}  // namespace covar::cli
