// The coordinator's local worker processes (`covar train --workers N`): started, restarted when
// they exit (a bounded number of times), killed when stalled, and reaped by PID at the end.
#pragma once

#include <sys/types.h>

#include <cstdint>
#include <set>
#include <string>
#include <vector>

#include "trainer/run_dir.h"

namespace covar {

class LocalWorkers {
 public:
  void start(const std::string& exe, const RunDir& dir, int n, int threads);
  bool ours(int64_t pid) const;
  // SIGKILLs pid if it is one of these workers (a stalled one); restart_dead() reaps it.
  bool kill_if_ours(pid_t pid);
  // Local workers that exited (crashed, killed) are started again, at most kRestartBudget times in
  // all; returns how many were restarted.
  int restart_dead();
  // Waits for every child (they exit on the shutdown control or when the coordinator is gone);
  // a child still running after the grace period is killed. Every child is reaped by its PID.
  // admitted: the PIDs the coordinator knows as ready workers; any other child (one still
  // joining, e.g. just restarted) cannot hear the shutdown control and gets SIGTERM at once.
  void stop(double grace_seconds, const std::set<int64_t>& admitted = {});
  ~LocalWorkers() { stop(0.0); }

 private:
  static constexpr int kRestartBudget = 8;
  pid_t spawn(int i);
  std::vector<pid_t> pids_;
  std::string exe_;
  RunDir dir_;
  int threads_ = 1;
  int restarts_ = 0;
};

}  // namespace covar
