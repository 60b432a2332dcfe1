#include "core/deadline.h"

#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <map>
#include <mutex>
#include <thread>

namespace covar {
namespace {

using Clock = std::chrono::steady_clock;

struct Watchdog {
  std::mutex m;
  std::condition_variable cv;
  uint64_t next_id = 1;
  std::map<uint64_t, std::pair<Clock::time_point, std::string>> armed;

  Watchdog() {
    std::thread([this] { watch(); }).detach();
  }
  [[noreturn]] void watch() {
    std::unique_lock<std::mutex> lock(m);
    for (;;) {
      if (armed.empty()) {
        cv.wait(lock);
        continue;
      }
      auto first = armed.begin();
      for (auto it = armed.begin(); it != armed.end(); ++it)
        if (it->second.first < first->second.first) first = it;
      if (Clock::now() >= first->second.first) {
        std::fprintf(stderr, "covar: %s\n", first->second.second.c_str());
        std::fflush(stderr);
        std::_Exit(1);  // the call that overran still holds its library's state: no unwinding
      }
      const Clock::time_point when = first->second.first;  // a copy: the entry may go while we wait
      cv.wait_until(lock, when);
    }
  }
};

// Never destroyed: the detached thread uses it until the process ends.
Watchdog& watchdog() {
  static Watchdog* w = new Watchdog();
  return *w;
}

}  // namespace

Deadline::Deadline(std::string message, std::chrono::milliseconds limit) {
  Watchdog& w = watchdog();
  std::lock_guard<std::mutex> lock(w.m);
  id_ = w.next_id++;
  w.armed.emplace(id_, std::make_pair(Clock::now() + limit, std::move(message)));
  w.cv.notify_one();
}

Deadline::~Deadline() {
  Watchdog& w = watchdog();
  std::lock_guard<std::mutex> lock(w.m);
  w.armed.erase(id_);
  w.cv.notify_one();
}

std::chrono::milliseconds hdf5_deadline() {
  if (const char* s = std::getenv("COVAR_HDF5_DEADLINE_S")) {
    char* end = nullptr;
    const double v = std::strtod(s, &end);
    if (end != s && *end == '\0' && v > 0 && v < 1e6) return std::chrono::milliseconds(int64_t(v * 1000));
  }
  return std::chrono::seconds(60);
}

}  // namespace covar
