// The worker process (`covar worker --join RUN_DIR`): joins the run's coordinator with the join
// token from RUN_DIR/join.json, builds its models from the config the coordinator sends, then
// computes the shards it is assigned until told to stop or the coordinator is gone.
#pragma once

#include <string>

#include "comm/comm.h"

namespace covar {

struct WorkerProcessOptions {
  std::string join;  // run directory, or the path of its join.json
  int threads = 1;
  int worker_id = -1;  // preferred id (local workers started by `covar train`)
  int join_timeout_s = 60;
  std::string dds_config;         // overrides the one in join.json (a run with dds.config, across hosts)
  std::string data;               // --data: this host's copy of the dataset (or where to generate it)
  std::string build_fingerprint;  // sent in Join; the coordinator refuses another build
};

// How a worker finds the run's dataset and checks it is the coordinator's (docs/multihost.md).
struct DataSpec {
  std::string source;  // "generated" (the embedded simulator, from [data.generate]) | "files"
  std::string path;    // the coordinator's absolute path
  std::string hash;    // data::content_hash, 16 hex digits
  std::string to_json() const;
  static DataSpec from_json(const std::string& text, const std::string& where);
};

// What a worker needs to find and be admitted to a run: RUN_DIR/join.json, mode 0600, written
// by the coordinator. Self-contained: a worker on another host needs it and the data, nothing
// else (docs/multihost.md).
struct JoinInfo {
  std::string run_id, join_token;
  int domain_id = -1;              // the run's DDS domain
  std::string coordinator;         // the coordinator's IPv4 address; "" = this host, loopback
  std::vector<std::string> peers;  // the run's other hosts (dds.peers): discovery between workers
  std::string dds_config;          // the coordinator's dds.config (a path on its host), if any
  int lease_ms = 1000;
  size_t chunk_bytes = size_t{1} << 20;
  int max_blocking_ms = 10000;
  DataSpec data;
  std::string config_text;  // the resolved run config ([data.generate] for regenerating)
  std::string build;        // the coordinator's build fingerprint (for messages)
};
void write_join_file(const std::string& path, const JoinInfo& info);
JoinInfo read_join_file(const std::string& path);
comm::CommConfig comm_config(const JoinInfo& info);

// Returns the process exit code: 0 after a stop/shutdown from the coordinator;
// kExitCoordinatorGone when the coordinator went away without one (killed, or lost to us).
inline constexpr int kExitCoordinatorGone = 3;
int run_worker(const WorkerProcessOptions& opt);

}  // namespace covar
