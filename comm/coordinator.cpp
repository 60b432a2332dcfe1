// The coordinator's end of the protocol (docs/protocol.md).
#include <algorithm>
#include <cstring>

#include "comm/links.h"
#include "core/error.h"
#include "core/log.h"

namespace covar::comm {

using detail::chunk_len;
using Clock = dds::Clock;

namespace {
enum Attach : dds_attach_t { kJoinData = 1, kReadyData, kGradData, kStatus };

// Constant-time comparison, so response timing does not leak how much of a token matched.
bool same_token(std::string_view a, std::string_view b) {
  unsigned diff = a.size() != b.size();
  for (size_t i = 0; i < std::max(a.size(), b.size()); ++i) {
    unsigned char x = i < a.size() ? a[i] : 0, y = i < b.size() ? b[i] : 0;
    diff |= x ^ y;
  }
  return diff == 0;
}
}  // namespace

namespace detail {
void clear_status(dds_entity_t e) {
  // Only the statuses enabled on this entity: a mask naming a status the entity does not have
  // (a writer status on a reader) is rejected and would clear nothing, leaving the waitset hot.
  uint32_t mask = 0, st = 0;
  dds::check(dds_get_status_mask(e, &mask), "get_status_mask");
  if (mask) dds::check(dds_take_status(e, &st, mask), "take_status");
}
}  // namespace detail

CoordinatorLink::Impl::Impl(const CommConfig& cfg, const CoordinatorOptions& o)
    : s(cfg),
      opt(o),
      chunks(detail::chunk_count_for(o.param_count, s.chunk_floats)),
      join_r(s.reader<covar_wire_Join>(s.t_join)),
      reply_w(s.writer<covar_wire_JoinReply>(s.t_reply)),
      ready_r(s.reader<covar_wire_Ready>(s.t_ready)),
      assign_w(s.writer<covar_wire_Assignment>(s.t_assign)),
      params_w(s.writer<covar_wire_ParamChunk>(s.t_params)),
      grad_r(s.reader<covar_wire_GradChunk>(s.t_grad)),
      control_w(s.writer<covar_wire_Control>(s.t_control)),
      ws(s.domain.participant()),
      gscratch(detail::kMaxChunkFloats) {
  if (cfg.join_token.empty()) fail("run {}: the coordinator needs a join token", cfg.run_id);
  COVAR_ASSERT(o.shard_count > 0, "shard_count must be positive");
  if (chunks > 65535)
    fail("run {}: {} floats need {} chunks of {} bytes; raise dds.chunk_bytes", cfg.run_id,
         o.param_count, chunks, cfg.chunk_bytes);
  step_floats = o.param_count;
  step_chunks = chunks;
  ws.attach(join_r.read_condition(), kJoinData);
  ws.attach(ready_r.read_condition(), kReadyData);
  ws.attach(grad_r.read_condition(), kGradData);
  for (dds_entity_t e :
       {join_r.get(), reply_w.get(), assign_w.get(), params_w.get(), control_w.get()})
    ws.attach(e, kStatus);
  // Allocated and pre-faulted once: no per-step heap growth on the receive path.
  grads.assign(o.param_count * o.shard_count, 0.0f);
  shards.resize(o.shard_count);
  for (auto& st : shards) st.have.assign(chunks, 0);
}

void CoordinatorLink::Impl::process(Clock::time_point now) {
  for (dds_entity_t e :
       {join_r.get(), reply_w.get(), assign_w.get(), params_w.get(), control_w.get()})
    detail::clear_status(e);
  dds_sample_info_t info;
  {
    detail::Scratch<covar_wire_Join> j;
    while (join_r.take(j.s, info)) on_join(j.s, info, now);
  }
  {
    detail::Scratch<covar_wire_Ready> r;
    while (ready_r.take(r.s, info)) on_ready(r.s, info);
  }
  // Gradients first: what a worker sent before it left is still good.
  while (grad_r.take(gscratch.s, info)) on_grad(gscratch.s, info);
  check_liveliness();
  flush_replies(now);
  check_ready();
}

void CoordinatorLink::Impl::on_join(const covar_wire_Join& j, const dds_sample_info_t& info,
                                    Clock::time_point now) {
  if (dds::get_str(j.run_id) != s.cfg.run_id) {
    ++counters.foreign_run;
    return;
  }
  dds::Guid from = join_r.sender(info.publication_handle);
  if (from.empty()) return;  // its writer is already gone
  PendingReply pr;
  pr.to = from;
  pr.deadline = now + std::chrono::seconds(10);
  pr.msg.nonce = j.nonce;
  dds::set_str(pr.msg.run_id, s.cfg.run_id);
  pr.msg.protocol_version = kProtocolVersion;
  pr.msg.param_count = opt.param_count;
  pr.msg.chunk_floats = static_cast<uint32_t>(s.chunk_floats);

  auto known = by_nonce.find(j.nonce);
  if (known != by_nonce.end()) {  // a repeated Join: answer again, identically
    pr.msg.accepted = true;
    pr.msg.worker_id = known->second;
    replies.push_back(pr);
    return;
  }
  std::string reason;
  if (j.protocol_version != kProtocolVersion)
    reason = fmt::format("protocol version {} is not the coordinator's {}", j.protocol_version,
                         kProtocolVersion);
  else if (!same_token(dds::get_str(j.join_token), s.cfg.join_token))
    reason = "wrong join token";
  // The requested id is a preference: a worker restarted under its old id may arrive before
  // its predecessor's lease has expired. (Results do not depend on ids: shards are reduced in
  // shard order.)
  uint32_t id = 0;
  if (j.requested_id >= 0 && !workers.count(static_cast<uint32_t>(j.requested_id))) {
    id = static_cast<uint32_t>(j.requested_id);
  } else {
    while (workers.count(id)) ++id;
  }
  if (!reason.empty()) {
    if (refused_nonces.insert(j.nonce).second) {
      ++counters.joins_refused;
      spdlog::warn("run {}: refused worker {} pid {}: {}", s.cfg.run_id, dds::get_str(j.host),
                   j.pid, reason);
    }
    pr.msg.accepted = false;
    dds::set_str(pr.msg.reason, reason);
    replies.push_back(pr);
    return;
  }
  WorkerRec w;
  w.info = WorkerInfo{id, std::string(dds::get_str(j.host)), j.pid, j.threads};
  w.nonce = j.nonce;
  w.guid = from;
  w.join_pub = info.publication_handle;
  workers.emplace(id, w);
  by_nonce.emplace(j.nonce, id);
  pr.msg.accepted = true;
  pr.msg.worker_id = id;
  replies.push_back(pr);
  spdlog::info("run {}: admitted worker {} ({} pid {}, {} threads)", s.cfg.run_id, id, w.info.host,
               w.info.pid, w.info.threads);
}

void CoordinatorLink::Impl::flush_replies(Clock::time_point now) {
  for (size_t i = 0; i < replies.size();) {
    PendingReply& pr = replies[i];
    bool sent = false;
    // A volatile writer delivers only to readers it has already matched: wait for the worker's.
    if (reply_w.matches_participant(pr.to)) {
      pr.msg.config_text = const_cast<char*>(opt.config_text.c_str());
      reply_w.write(pr.msg);
      reply_w.unregister(&pr.msg);  // one instance per nonce: do not keep them
      pr.msg.config_text = nullptr;
      sent = true;
    }
    if (sent || now > pr.deadline) {
      replies.erase(replies.begin() + static_cast<ptrdiff_t>(i));
    } else {
      ++i;
    }
  }
}

void CoordinatorLink::Impl::on_ready(const covar_wire_Ready& r, const dds_sample_info_t& info) {
  if (dds::get_str(r.run_id) != s.cfg.run_id) {
    ++counters.foreign_run;
    return;
  }
  auto it = workers.find(r.worker_id);
  if (it == workers.end() || it->second.nonce != r.nonce ||
      ready_r.sender(info.publication_handle) != it->second.guid) {
    ++counters.unknown_sender;
    return;
  }
  if (it->second.state == State::admitted) it->second.state = State::ready_pending;
}

void CoordinatorLink::Impl::check_ready() {
  for (auto& [id, w] : workers) {
    if (w.state != State::ready_pending) continue;
    // The worker has matched our writers; we must have matched its readers too, or the first
    // parameters would not reach it (DDS-NOTES: matched is not ready).
    if (params_w.matches_participant(w.guid) && assign_w.matches_participant(w.guid) &&
        control_w.matches_participant(w.guid)) {
      w.state = State::ready;
      events.ready.push_back(w.info);
      spdlog::info("run {}: worker {} ready", s.cfg.run_id, id);
    }
  }
}

void CoordinatorLink::Impl::check_liveliness() {
  if (workers.empty()) return;
  // A worker lives while its Join writer is matched: a clean exit unmatches it at once, a
  // SIGKILL when its participant's lease expires (liveliness).
  std::vector<dds_instance_handle_t> live = join_r.matched_publications();
  for (auto it = workers.begin(); it != workers.end();) {
    if (std::find(live.begin(), live.end(), it->second.join_pub) != live.end()) {
      ++it;
      continue;
    }
    spdlog::warn("run {}: worker {} ({} pid {}) is gone", s.cfg.run_id, it->first,
                 it->second.info.host, it->second.info.pid);
    if (it->second.state == State::ready) events.gone.push_back(it->first);
    join_r.forget(it->second.join_pub);
    for (auto& st : shards)
      if (st.worker == static_cast<int64_t>(it->first) && !st.complete) st.worker = -1;
    by_nonce.erase(it->second.nonce);
    it = workers.erase(it);
  }
}

void CoordinatorLink::Impl::on_grad(const covar_wire_GradChunk& g, const dds_sample_info_t& info) {
  if (dds::get_str(g.run_id) != s.cfg.run_id) {
    ++counters.foreign_run;
    return;
  }
  auto w = workers.find(g.worker_id);
  if (w == workers.end() || w->second.state != State::ready ||
      grad_r.sender(info.publication_handle) != w->second.guid) {
    ++counters.unknown_sender;
    return;
  }
  if (!step_started || g.step > step) {
    ++counters.future;
    return;
  }
  if (g.step < step) {
    ++counters.stale;
    return;
  }
  const size_t P = step_floats;
  if (g.shard >= opt.shard_count || g.chunk_count != step_chunks || g.chunk >= g.chunk_count ||
      g.total_floats != P || g.payload._length != chunk_len(g.chunk, P, s.chunk_floats)) {
    ++counters.malformed;
    return;
  }
  if (detail::checksum(g.payload._buffer, g.payload._length) != g.checksum) {
    ++counters.bad_checksum;
    return;
  }
  ShardState& st = shards[g.shard];
  if (st.complete) {
    ++counters.duplicate;
    return;
  }
  if (st.worker != static_cast<int64_t>(g.worker_id)) {
    ++counters.unassigned;
    return;
  }
  if (g.param_version != st.version) {
    ++(g.param_version < st.version ? counters.stale : counters.malformed);
    return;
  }
  if (st.have[g.chunk]) {
    ++counters.duplicate;
    return;
  }
  LossStats loss;
  std::copy(std::begin(g.loss_sum), std::end(g.loss_sum), loss.sum.begin());
  std::copy(std::begin(g.loss_count), std::end(g.loss_count), loss.count.begin());
  loss.compute_seconds = g.compute_seconds;
  if (st.received == 0) {
    st.loss = loss;
  } else if (!st.loss.same_bits(loss)) {
    ++counters.malformed;
    return;
  }
  const size_t cap = opt.param_count;
  float* dst = grads.data() + static_cast<size_t>(g.shard) * cap +
               static_cast<size_t>(g.chunk) * s.chunk_floats;
  std::memcpy(dst, g.payload._buffer, g.payload._length * sizeof(float));
  st.have[g.chunk] = 1;
  if (++st.received == step_chunks) {
    st.complete = true;
    events.shards.push_back(ShardGradient{
        step, g.shard, g.worker_id, st.version,
        std::span<const float>(grads.data() + static_cast<size_t>(g.shard) * cap, P), st.loss});
  }
}

void CoordinatorLink::Impl::write_param_chunk(std::string_view run_id, uint64_t version,
                                              uint32_t chunk, uint32_t count, uint64_t total,
                                              const float* p, size_t n, uint64_t sum) {
  covar_wire_ParamChunk m{};
  m.chunk = chunk;
  dds::set_str(m.run_id, run_id);
  m.version = version;
  m.chunk_count = count;
  m.total_floats = total;
  m.checksum = sum;
  m.payload._buffer =
      const_cast<float*>(p);  // serialised from the caller's memory, not copied first
  m.payload._length = m.payload._maximum = static_cast<uint32_t>(n);
  m.payload._release = false;
  params_w.write(m);
}

// ---------------------------------------------------------------------------------------------

CoordinatorLink::CoordinatorLink(const CommConfig& cfg, const CoordinatorOptions& opt)
    : impl_(std::make_unique<Impl>(cfg, opt)) {}
CoordinatorLink::~CoordinatorLink() = default;

std::vector<WorkerInfo> CoordinatorLink::wait_for_workers(size_t min_workers, Millis timeout) {
  auto deadline = Clock::now() + timeout;
  for (;;) {
    impl_->process(Clock::now());
    auto w = workers();
    if (w.size() >= min_workers || Clock::now() >= deadline) return w;
    impl_->ws.wait_until(deadline);
  }
}

std::vector<WorkerInfo> CoordinatorLink::workers() const {
  std::vector<WorkerInfo> r;
  for (auto& [id, w] : impl_->workers)
    if (w.state == Impl::State::ready) r.push_back(w.info);
  return r;
}

void CoordinatorLink::publish_parameters(uint64_t version, std::span<const float> params) {
  Impl& m = *impl_;
  COVAR_ASSERT(params.size() <= m.opt.param_count, "publish_parameters: {} floats, capacity {}",
               params.size(), m.opt.param_count);
  const size_t cf = m.s.chunk_floats;
  const size_t n_chunks = detail::chunk_count_for(params.size(), cf);
  for (size_t i = 0; i < n_chunks; ++i) {
    size_t n = chunk_len(i, params.size(), cf);
    const float* p = params.data() + i * cf;
    m.write_param_chunk(m.s.cfg.run_id, version, static_cast<uint32_t>(i),
                        static_cast<uint32_t>(n_chunks), params.size(), p, n,
                        detail::checksum(p, n));
  }
}

void CoordinatorLink::begin_step(uint64_t step, size_t grad_floats) {
  Impl& m = *impl_;
  COVAR_ASSERT(!m.step_started || step > m.step, "begin_step({}) after step {}", step, m.step);
  if (grad_floats == 0) grad_floats = m.opt.param_count;
  COVAR_ASSERT(grad_floats <= m.opt.param_count, "begin_step: {} floats, capacity {}", grad_floats,
               m.opt.param_count);
  m.step_floats = grad_floats;
  m.step_chunks = detail::chunk_count_for(grad_floats, m.s.chunk_floats);
  m.step = step;
  m.step_started = true;
  for (auto& st : m.shards) {
    st.worker = -1;
    st.version = 0;
    std::fill(st.have.begin(), st.have.end(), 0);
    st.received = 0;
    st.complete = false;
    st.loss = {};
  }
  m.events.shards.clear();  // their spans point into buffers that are about to be reused
}

bool CoordinatorLink::assign(uint32_t worker_id, uint32_t stage, uint64_t param_version,
                             std::span<const uint32_t> shard_list) {
  Impl& m = *impl_;
  COVAR_ASSERT(m.step_started, "assign() before begin_step()");
  auto w = m.workers.find(worker_id);
  if (w == m.workers.end() || w->second.state != Impl::State::ready) return false;
  std::vector<uint32_t> list;
  for (uint32_t sh : shard_list) {
    COVAR_ASSERT(sh < m.opt.shard_count, "shard {} of {}", sh, m.opt.shard_count);
    Impl::ShardState& st = m.shards[sh];
    if (st.complete) continue;
    st.worker = worker_id;
    st.version = param_version;
    std::fill(st.have.begin(), st.have.end(), 0);
    st.received = 0;
    list.push_back(sh);
  }
  covar_wire_Assignment a{};
  a.worker_id = worker_id;
  dds::set_str(a.run_id, m.s.cfg.run_id);
  a.step = m.step;
  a.stage = stage;
  a.param_version = param_version;
  a.shards._buffer = list.data();
  a.shards._length = a.shards._maximum = static_cast<uint32_t>(list.size());
  a.shards._release = false;
  m.assign_w.write(a);
  return true;
}

CoordinatorEvents CoordinatorLink::poll(Millis timeout) {
  Impl& m = *impl_;
  auto deadline = Clock::now() + timeout;
  for (;;) {
    m.process(Clock::now());
    if (!m.events.empty() || Clock::now() >= deadline) {
      CoordinatorEvents r = std::move(m.events);
      m.events = {};
      return r;
    }
    m.ws.wait_until(deadline);
  }
}

void CoordinatorLink::send_control(ControlKind kind, uint64_t step, std::string_view reason) {
  Impl& m = *impl_;
  covar_wire_Control c{};
  dds::set_str(c.run_id, m.s.cfg.run_id);
  c.seq = ++m.control_seq;
  c.kind = static_cast<covar_wire_ControlKind>(kind);
  c.step = step;
  dds::set_str(c.reason, reason);
  m.control_w.write(c);
}

const Counters& CoordinatorLink::counters() const {
  return impl_->counters;
}
uint32_t CoordinatorLink::domain_id() const {
  return impl_->s.domain_id;
}
size_t CoordinatorLink::chunk_floats() const {
  return impl_->s.chunk_floats;
}

}  // namespace covar::comm
