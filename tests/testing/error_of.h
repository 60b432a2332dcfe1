// The message of the covar::Error that f() throws, or "(no error)": for tests of one-line errors.
#pragma once

#include <functional>
#include <string>

#include "core/error.h"

namespace covar::testing {

inline std::string error_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const covar::Error& e) {
    return e.what();
  }
  return "(no error)";
}

}  // namespace covar::testing
