// An outsider, for the hostile-peer tests (test-only: the covar_comm_hostile library of tests/comm,
// never linked into covar): a DDS participant in a run's domain and partition (both follow from
// the run id, which a local user can learn) that does not know the run secret.
// It tries what docs/protocol.md "Threat model" lists; every attempt must fail. Not for
// production.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "comm/comm.h"

namespace covar::comm::hostile {

class Peer {
 public:
  // cfg.run_id, domain and DDS settings as the run's; cfg.join_token is the outsider's guess.
  explicit Peer(const CommConfig& cfg);
  ~Peer();
  Peer(const Peer&) = delete;
  Peer& operator=(const Peer&) = delete;

  // Eavesdrops: the sealed bytes of the next parameter chunk on the wire (empty on timeout);
  // *opened says whether they opened under its guess at the secret.
  std::vector<uint8_t> capture_param_chunk(Millis timeout, bool* opened = nullptr);
  // Captures the next gradient chunk a worker sends and keeps it (false on timeout).
  bool capture_grad_chunk(Millis timeout);
  // Writes the captured gradient chunk again, byte for byte, from this participant.
  void replay_grad_chunk();
  // A gradient chunk of its own, sealed under its guess at the secret.
  void inject_grad_chunk(uint32_t shard, uint32_t chunk, size_t floats);
  // The workers' chain (train.reduce = "workers"): captures the next chunk of a sum sent to
  // worker `to` on its fold topic; writes it again to that worker; writes one of its own there.
  bool capture_fold_chunk(uint32_t to, Millis timeout);
  void replay_fold_chunk();
  void inject_fold_chunk(uint32_t to, uint32_t chunk, size_t floats);
  // Sends a Join sealed under its guess and waits for an answer: the coordinator's clear
  // refusal, or "" when nothing came within the timeout.
  std::string join(Millis timeout);
  // Answers every other Join it sees within the timeout (at most `max`) with a forged
  // acceptance (sealed under its guess, carrying a config of its choosing) and a forged clear
  // refusal. Returns how many Joins it answered.
  int forge_join_replies(Millis timeout, int max);
  // Readers of the coordinator's topics that never take and hold at most one sample each
  // (KEEP_ALL, max_samples 1), so they never acknowledge more; they stay until the peer exits.
  void stall_readers();
  // Whether this peer's readers of covar_params are matched by a coordinator (it is in the run).
  bool sees_coordinator() const;

  struct Impl;

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace covar::comm::hostile
