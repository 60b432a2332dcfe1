// What every fuzz target shares. A covar::Error is the expected answer to bad input (main()
// prints it and exits 1); any other exception would escape main() and abort the program, so it
// escapes here too and libFuzzer reports it, like a crash, a leak or undefined behaviour.
#pragma once

#include <unistd.h>

#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <string>
#include <string_view>
#include <vector>

#include "core/error.h"

namespace covar::fuzz {

// COVAR_FUZZ_PRINT=1 prints each error (to see what a seed or a crash input is refused for).
template <typename F>
void expect_covar_error_or_success(F&& f) {
  static const bool print = std::getenv("COVAR_FUZZ_PRINT") != nullptr;
  try {
    f();
  } catch (const Error& e) {
    if (print) std::fprintf(stderr, "covar error: %s\n", e.what());
  }
}

// The input split at NUL bytes: the first part and up to max_rest further ones (for targets that
// take a file plus a few strings).
inline std::vector<std::string> split_at_nul(const uint8_t* data, size_t size, size_t max_rest) {
  std::vector<std::string> parts(1);
  for (size_t i = 0; i < size; ++i) {
    if (data[i] == 0 && parts.size() <= max_rest)
      parts.emplace_back();
    else
      parts.back().push_back(static_cast<char>(data[i]));
  }
  return parts;
}

// A directory of this process's own on tmpfs, for the one reader that needs a path (a config's
// `base` is resolved relative to the file). Created once, reused for every input; libFuzzer
// does not always run atexit handlers, so scripts/fuzz.sh removes it.
inline const std::filesystem::path& scratch_dir() {
  static const std::filesystem::path dir = [] {
    std::filesystem::path d = std::filesystem::path("/dev/shm") / ("covar-fuzz-" + std::to_string(::getpid()));
    std::filesystem::create_directories(d);
    return d;
  }();
  return dir;
}

}  // namespace covar::fuzz
