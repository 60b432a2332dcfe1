// The coordinator (`covar train`): resolves the config and run directory, makes the data,
// launches local workers (or computes in-process with --workers 0), then runs the stages —
// video_pretrain → cotrain → refine — step by step: publish parameters, assign the step's
// micro-shards, collect one gradient per shard, reduce them in shard order, apply AdamW and
// the LR schedule, update the EMA, log, checkpoint, sample and evaluate on schedule.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace covar {

struct TrainOptions {
  std::string config;
  std::vector<std::string> overrides;
  int workers = 2;  // local worker processes; 0 = compute in this process (no DDS)
  int threads = 1;  // per worker (and the coordinator's own compute with --workers 0)
  // The coordinator's own threads when workers compute (its optimizer, EMA, evaluation run while
  // they wait for the next parameters); 0: as many as the CPUs this process may run on.
  int coordinator_threads = 0;
  std::string run_dir;  // default runs/<name>
  bool resume = false;
  std::string resume_path;    // a checkpoint; empty = the latest valid one
  int64_t stop_at_step = -1;  // stop (checkpointed) once this many steps are done
  std::string self_exe;       // the covar binary local workers run
  bool progress = true;
  bool skip_eval = false;              // no sampling or evaluation hooks (tests of the step loop)
  bool accept_config_change = false;   // --resume with keys that change the trajectory
  std::string build_fingerprint;       // this binary's (apps/build_info.h); workers must match it
  bool accept_build_mismatch = false;  // admit workers of another build (recorded; bitwise guarantee void)
};

// Runs training; returns the process exit code (0 done or stopped at --stop-at-step,
// 130 interrupted). User errors throw covar::Error.
int train(const TrainOptions& opt);

}  // namespace covar
