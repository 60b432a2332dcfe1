#include "comm/inject.h"

#include "comm/links.h"

namespace covar::comm::inject {

void send_grad_chunk(WorkerLink& w, const GradChunkFields& f) {
  covar_wire_GradChunk g{};
  g.shard = f.shard;
  g.chunk = f.chunk;
  dds::set_str(g.run_id, f.run_id);
  g.step = f.step;
  g.worker_id = f.worker_id;
  g.param_version = f.param_version;
  g.chunk_count = f.chunk_count;
  g.total_floats = f.total_floats;
  std::copy(f.loss.sum.begin(), f.loss.sum.end(), g.loss_sum);
  std::copy(f.loss.count.begin(), f.loss.count.end(), g.loss_count);
  g.compute_seconds = f.loss.compute_seconds;
  g.checksum =
      detail::checksum(f.payload.data(), f.payload.size()) ^ (f.corrupt_checksum ? 1u : 0u);
  g.payload._buffer = const_cast<float*>(f.payload.data());
  g.payload._length = g.payload._maximum = static_cast<uint32_t>(f.payload.size());
  g.payload._release = false;
  w.impl().grad_w.write(g);
}

void send_param_chunk(CoordinatorLink& c, const ParamChunkFields& f) {
  c.impl().write_param_chunk(
      f.run_id, f.version, f.chunk, f.chunk_count, f.total_floats, f.payload.data(),
      f.payload.size(),
      detail::checksum(f.payload.data(), f.payload.size()) ^ (f.corrupt_checksum ? 1u : 0u));
}

void send_assignment(CoordinatorLink& c, const std::string& run_id, uint32_t worker_id,
                     uint64_t step, uint64_t param_version, const std::vector<uint32_t>& shards) {
  covar_wire_Assignment a{};
  a.worker_id = worker_id;
  dds::set_str(a.run_id, run_id);
  a.step = step;
  a.param_version = param_version;
  a.shards._buffer = const_cast<uint32_t*>(shards.data());
  a.shards._length = a.shards._maximum = static_cast<uint32_t>(shards.size());
  a.shards._release = false;
  c.impl().assign_w.write(a);
}

void send_control(CoordinatorLink& c, const std::string& run_id, uint64_t seq, ControlKind kind) {
  covar_wire_Control m{};
  dds::set_str(m.run_id, run_id);
  m.seq = seq;
  m.kind = static_cast<covar_wire_ControlKind>(kind);
  c.impl().control_w.write(m);
}

void send_join(WorkerLink& w, const std::string& run_id, const std::string& token,
               uint32_t protocol_version, uint64_t nonce) {
  covar_wire_Join j{};
  j.nonce = nonce;
  dds::set_str(j.run_id, run_id);
  dds::set_str(j.join_token, token);
  j.protocol_version = protocol_version;
  dds::set_str(j.host, "injected");
  j.pid = 0;
  j.threads = 1;
  j.requested_id = -1;
  w.impl().join_w.write(j);
}

}  // namespace covar::comm::inject
