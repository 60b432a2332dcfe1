// The worker process (`covar worker --join RUN_DIR`): joins the run's coordinator with the join
// token from RUN_DIR/join.json, builds its models from the config the coordinator sends, then
// computes the shards it is assigned until told to stop or the coordinator is gone.
#pragma once

#include <string>

#include "comm/comm.h"

namespace covar {

struct WorkerProcessOptions {
  std::string join;     // run directory, or the path of its join.json
  int threads = 1;
  int worker_id = -1;   // preferred id (local workers started by `covar train`)
  int join_timeout_s = 60;
  std::string dds_config;  // overrides the one in join.json (multi-host)
};

// What a worker needs to find and be admitted to a run (RUN_DIR/join.json, mode 0600).
struct JoinInfo {
  std::string run_id, join_token, dds_config;
  int lease_ms = 1000;
  size_t chunk_bytes = size_t{1} << 20;
};
void write_join_file(const std::string& path, const JoinInfo& info);
JoinInfo read_join_file(const std::string& path);
comm::CommConfig comm_config(const JoinInfo& info);

// Returns the process exit code: 0 after a stop/shutdown from the coordinator;
// kExitCoordinatorGone when the coordinator went away without one (killed, or lost to us).
inline constexpr int kExitCoordinatorGone = 3;
int run_worker(const WorkerProcessOptions& opt);

}  // namespace covar
