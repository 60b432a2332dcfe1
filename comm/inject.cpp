#include "comm/inject.h"

#include "comm/links.h"
#include "core/error.h"

namespace covar::comm::inject {

// Every message here is sealed with the link's own keys (a member misbehaving), so receivers get
// past the seal and the checks after it are what is tested; hostile.cpp has the outsider.

void send_grad_chunk(WorkerLink& w, const GradChunkFields& f) {
  ShardLoss loss = f.loss;
  const uint64_t sum = detail::checksum(f.payload.data(), f.payload.size()) ^ (f.corrupt_checksum ? 1u : 0u);
  w.impl().write_grad_chunk(
      WorkerLink::Impl::GradHeader{f.step, f.worker_id, f.param_version, f.chunk_count, f.total_floats, sum, loss},
      f.shard, f.chunk, f.payload.data(), f.payload.size(), f.run_id);
}

void send_param_chunk(CoordinatorLink& c, const ParamChunkFields& f) {
  c.impl().write_param_chunk(f.run_id, f.version, f.chunk, f.chunk_count, f.total_floats, f.payload.data(),
                             f.payload.size(),
                             detail::checksum(f.payload.data(), f.payload.size()) ^ (f.corrupt_checksum ? 1u : 0u));
}

void send_assignment(CoordinatorLink& c, const std::string& run_id, uint32_t worker_id, uint64_t step,
                     uint64_t param_version, const std::vector<uint32_t>& shards) {
  c.impl().write_assignment(run_id, worker_id, step, 0, param_version, shards);
}

void send_control(CoordinatorLink& c, const std::string& run_id, uint64_t seq, ControlKind kind) {
  c.impl().write_control(run_id, seq, static_cast<uint32_t>(kind), 0, {});
}

void send_join(WorkerLink& w, const std::string& run_id, const std::string& token, uint32_t protocol_version,
               uint64_t nonce) {
  WorkerLink::Impl& m = w.impl();
  // Sealed under the keys of (run_id, token), for w's participant.
  crypto::Sealer sealer(crypto::derive_run_keys(run_id, token)[crypto::Topic::join], m.s.domain.guid());
  covar_wire_Join j{};
  j.nonce = nonce;
  dds::set_str(j.run_id, run_id);
  j.protocol_version = protocol_version;
  std::vector<uint8_t> body, sealed;
  crypto::BodyWriter b(body);
  b.str("injected");
  b.put(int64_t{0}).put(uint32_t{1}).put(int32_t{-1});
  sealer.seal(body, crypto::Ad(crypto::Topic::join).str(run_id).u64(nonce).u32(protocol_version).bytes(), sealed);
  detail::set_sealed(j.sealed, sealed);
  m.join_w.write(j);
}

void replay_last_grad_chunk(WorkerLink& w) {
  WorkerLink::Impl& m = w.impl();
  COVAR_ASSERT(m.grad_s.next_seq() > 1, "no gradient chunk sent yet");
  covar_wire_GradChunk g{};
  g.shard = m.last_grad_shard;
  g.chunk = m.last_grad_chunk;
  dds::set_str(g.run_id, m.s.cfg.run_id);
  // the sealed bytes of the last chunk, unchanged
  detail::set_sealed(g.sealed, m.send_buf.data(), m.last_grad_sealed);
  m.grad_w.write(g);
}

}  // namespace covar::comm::inject
