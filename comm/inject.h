// Fault injection for tests: writes protocol messages with arbitrary (wrong) fields from an
// existing link's participant, sealed with that link's keys (a member that misbehaves), to check
// that receivers drop and count them. Not for production. The outsider, who does not know the
// secret, is tests/comm/hostile.h (test-only).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "comm/comm.h"

namespace covar::comm::inject {

struct GradChunkFields {
  std::string run_id;
  uint64_t step = 0;
  uint32_t shard = 0;
  uint32_t chunk = 0;
  uint32_t chunk_count = 1;
  uint32_t worker_id = 0;
  uint64_t param_version = 0;
  uint64_t total_floats = 0;
  std::vector<float> payload;
  bool corrupt_checksum = false;  // send a checksum that does not match the payload
  ShardLoss loss;
};
void send_grad_chunk(WorkerLink& w, const GradChunkFields& f);

struct ParamChunkFields {
  std::string run_id;
  uint64_t version = 0;
  uint32_t chunk = 0;
  uint32_t chunk_count = 1;
  uint64_t total_floats = 0;
  std::vector<float> payload;
  bool corrupt_checksum = false;
};
void send_param_chunk(CoordinatorLink& c, const ParamChunkFields& f);

// An Assignment or a Control with the given fields from c's participant.
void send_assignment(CoordinatorLink& c, const std::string& run_id, uint32_t worker_id, uint64_t step,
                     uint64_t param_version, const std::vector<uint32_t>& shards);
void send_control(CoordinatorLink& c, const std::string& run_id, uint64_t seq, ControlKind kind);

// A Join with the given fields from w's participant (w need not have joined), sealed under the
// keys of (run_id, token).
void send_join(WorkerLink& w, const std::string& run_id, const std::string& token, uint32_t protocol_version,
               uint64_t nonce);

// Writes the last gradient chunk w sent again, byte for byte, from w's own participant (what a
// peer that spoofs w's RTPS identity could do): the coordinator counts it as replayed.
void replay_last_grad_chunk(WorkerLink& w);

}  // namespace covar::comm::inject
