// A deadline for calls into libraries that may never return: HDF5 1.10 loops forever on some
// corrupt files (docs/fuzzing.md, "HDF5's own hangs"). While a Deadline is alive, a watchdog
// thread waits; if the Deadline is still alive when its time is up, the process prints its
// message as one line ("covar: MESSAGE") and exits with status 1, since the call cannot be
// abandoned safely. Nothing else happens on the normal path: arming and disarming take a lock.
#pragma once

#include <chrono>
#include <cstdint>
#include <string>

namespace covar {

class Deadline {
 public:
  Deadline(std::string message, std::chrono::milliseconds limit);
  ~Deadline();
  Deadline(const Deadline&) = delete;
  Deadline& operator=(const Deadline&) = delete;

 private:
  uint64_t id_;
};

// The time a single HDF5 metadata read may take before the process gives up on the file:
// COVAR_HDF5_DEADLINE_S seconds when set (a positive number), else 60.
std::chrono::milliseconds hdf5_deadline();

}  // namespace covar
