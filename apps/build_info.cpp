#include "apps/build_info.h"

#include <fmt/format.h>
#include <Eigen/Core>

#include "build_commit.h"  // generated at every build (cmake/build_commit.cmake)

#ifndef COVAR_BUILD_FLAGS
#define COVAR_BUILD_FLAGS "unknown"
#endif

namespace covar::cli {

namespace {
// The x86-64 micro-architecture level the kernels were compiled for, and the extensions beyond it
// that change code paths (bf16, AMX, VNNI). Two builds that differ here can round differently.
std::string isa() {
  std::string level = "x86-64";
#if defined(__x86_64__)
#if defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512CD__) && defined(__AVX512DQ__) && \
    defined(__AVX512VL__)
  level = "x86-64-v4";
#elif defined(__AVX2__) && defined(__FMA__) && defined(__BMI2__)
  level = "x86-64-v3";
#elif defined(__SSE4_2__) && defined(__POPCNT__)
  level = "x86-64-v2";
#endif
#else
  level = "non-x86";
#endif
  std::string extra;
#if defined(__AVX512BF16__)
  extra += " avx512bf16";
#endif
#if defined(__AVX512FP16__)
  extra += " avx512fp16";
#endif
#if defined(__AVX512VNNI__)
  extra += " avx512vnni";
#endif
#if defined(__AMX_TILE__)
  extra += " amx-tile";
#endif
#if defined(__AMX_BF16__)
  extra += " amx-bf16";
#endif
#if defined(__FMA__)
  extra += " fma";
#endif
  return level + extra;
}

std::string compiler() {
#if defined(__clang__)
  return fmt::format("clang {}.{}.{}", __clang_major__, __clang_minor__, __clang_patchlevel__);
#elif defined(__GNUC__)
  return fmt::format("gcc {}.{}.{}", __GNUC__, __GNUC_MINOR__, __GNUC_PATCHLEVEL__);
#else
  return "unknown";
#endif
}
}  // namespace

std::string build_fingerprint() {
  return fmt::format("version={}\ncommit={}\ncompiler={}\nflags={}\nisa={}\neigen={}.{}.{}\ngemm={}\n", COVAR_VERSION,
                     COVAR_COMMIT, compiler(), COVAR_BUILD_FLAGS, isa(), EIGEN_WORLD_VERSION, EIGEN_MAJOR_VERSION,
                     EIGEN_MINOR_VERSION, COVAR_GEMM_KERNELS);
}

std::string build_summary() {
  return fmt::format("covar {} (commit {}; {}; {}; {}; Eigen {}.{}.{}; GEMM kernels {})", COVAR_VERSION, COVAR_COMMIT,
                     compiler(), COVAR_BUILD_FLAGS, isa(), EIGEN_WORLD_VERSION, EIGEN_MAJOR_VERSION,
                     EIGEN_MINOR_VERSION, COVAR_GEMM_KERNELS);
}

}  // namespace covar::cli
