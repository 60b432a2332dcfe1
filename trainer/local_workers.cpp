#include "trainer/local_workers.h"

#include <signal.h>
#include <sys/wait.h>

#include <fmt/format.h>

#include <algorithm>
#include <chrono>
#include <thread>

#include "core/error.h"
#include "core/spawn.h"

namespace covar {

void LocalWorkers::start(const std::string& exe, const RunDir& dir, int n, int threads) {
  exe_ = exe;
  dir_ = dir;
  threads_ = threads;
  for (int i = 0; i < n; ++i) pids_.push_back(spawn(i));
}

bool LocalWorkers::ours(int64_t pid) const {
  return std::find(pids_.begin(), pids_.end(), pid_t(pid)) != pids_.end();
}

bool LocalWorkers::kill_if_ours(pid_t pid) {
  for (pid_t p : pids_)
    if (p > 0 && p == pid) return ::kill(p, SIGKILL) == 0;
  return false;
}

int LocalWorkers::restart_dead() {
  int n = 0;
  for (size_t i = 0; i < pids_.size(); ++i) {
    int status = 0;
    if (pids_[i] <= 0 || ::waitpid(pids_[i], &status, WNOHANG) != pids_[i]) continue;
    pids_[i] = -1;  // reaped
    if (restarts_ < kRestartBudget) {
      pids_[i] = spawn(int(i));
      ++restarts_, ++n;
    }
  }
  return n;
}

pid_t LocalWorkers::spawn(int i) {
  const std::string out = (dir_.logs() / fmt::format("worker-{}.out", i)).string();
  const std::vector<std::string> args = {
      exe_,          "worker",         "--join", dir_.root.string(), "--threads", std::to_string(threads_),
      "--worker-id", std::to_string(i)};
  std::string err;
  const pid_t pid = spawn_logged(args, out, true, &err);
  if (pid < 0) fail("cannot start worker {} ({}): {}", i, exe_, err);
  return pid;
}

void LocalWorkers::stop(double grace_seconds, const std::set<int64_t>& admitted) {
  using Clock = std::chrono::steady_clock;
  const auto deadline = Clock::now() + std::chrono::duration<double>(grace_seconds);
  for (pid_t pid : pids_)
    if (pid > 0 && !admitted.contains(pid)) ::kill(pid, SIGTERM);
  for (pid_t pid : pids_) {
    if (pid <= 0) continue;
    int status = 0;
    for (;;) {
      const pid_t r = ::waitpid(pid, &status, WNOHANG);
      if (r == pid || r < 0) break;
      if (Clock::now() >= deadline) {
        ::kill(pid, SIGKILL);
        ::waitpid(pid, &status, 0);
        break;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(20));  // bounded wait for exit, not synchronisation
    }
  }
  pids_.clear();
}

}  // namespace covar
