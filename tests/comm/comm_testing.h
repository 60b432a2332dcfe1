// What the comm tests (test_comm.cpp, test_hostile.cpp) share: the peer program they start, how
// long they wait for it, and run names that no concurrent test run shares (the DDS domain and
// partition follow from the name, so two suites on one machine never see each other's traffic).
#pragma once

#include <unistd.h>

#include <fmt/format.h>

#include <random>
#include <string>

#include "comm/comm.h"

namespace covar::testing {

inline const std::string kPeer = COMM_PEER_EXE;
inline const comm::Millis kWait{20000};  // generous: a loaded 2-core machine

// "<prefix>-<tag>-<pid>-<random>": the prefix names the file (t: test_comm, h: test_hostile).
inline std::string run_name(const char* prefix, const char* tag) {
  return fmt::format("{}-{}-{}-{}", prefix, tag, getpid(), std::random_device{}() % 100000);
}

}  // namespace covar::testing
