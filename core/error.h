// Errors. User errors (bad file, key, config, flag) throw covar::Error with one line that says
// what and where; the binary prints it and exits non-zero. Programmer errors use COVAR_ASSERT.
#pragma once

#include <fmt/format.h>

#include <stdexcept>
#include <string>

namespace covar {

class Error : public std::runtime_error {
 public:
  explicit Error(const std::string& what) : std::runtime_error(what) {}
};

template <typename... Args>
[[noreturn]] void fail(fmt::format_string<Args...> f, Args&&... args) {
  throw Error(fmt::format(f, std::forward<Args>(args)...));
}

[[noreturn]] void assert_failed(const char* expr, const char* file, int line, const std::string& msg);

}  // namespace covar

#define COVAR_ASSERT(cond, ...)                                                                    \
  do {                                                                                             \
    if (!(cond)) ::covar::assert_failed(#cond, __FILE__, __LINE__, ::fmt::format("" __VA_ARGS__)); \
  } while (0)
