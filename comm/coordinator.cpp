// The coordinator's end of the protocol (docs/protocol.md).
#include <algorithm>
#include <cstring>

#include <fmt/ranges.h>

#include "comm/links.h"
#include "core/error.h"
#include "core/fingerprint.h"
#include "core/log.h"
#include "core/parallel.h"

namespace covar::comm {

using detail::chunk_len;
using Clock = dds::Clock;

namespace {
enum Attach : dds_attach_t { kJoinData = 1, kReadyData, kGradData, kStatus };

constexpr size_t kMaxRefusedNonces = 4096;  // a flood of bad Joins cannot grow the set further
}  // namespace

namespace detail {
void count_sealed_drop(uint64_t& counter, std::string_view run_id, const char* what) {
  ++counter;
  uint64_t p = 1;
  while (p < counter && p <= UINT64_MAX / 10) p *= 10;
  if (p == counter) spdlog::warn("run {}: {} message(s) dropped so far: {}", run_id, counter, what);
}

bool open_fresh(crypto::Opener& o, std::span<uint8_t> sealed, std::span<const uint8_t> ad, const dds::Guid& from,
                uint64_t instance, Counters& counters, std::string_view run_id, std::span<const uint8_t>& plain) {
  uint64_t seq = 0;
  if (!o.open(sealed, ad, from, plain, seq)) {
    count_sealed_drop(counters.bad_seal, run_id, "does not open (bad_seal)");
    return false;
  }
  if (!o.fresh(from, instance, seq)) {
    count_sealed_drop(counters.replayed, run_id, "replayed");
    return false;
  }
  return true;
}

std::string describe(const Counters& c) {
  return fmt::format(
      "foreign_run {} unknown_sender {} stale {} future {} duplicate {} unassigned {} malformed {} "
      "bad_checksum {} bad_seal {} replayed {} joins_refused {}",
      c.foreign_run, c.unknown_sender, c.stale, c.future, c.duplicate, c.unassigned, c.malformed, c.bad_checksum,
      c.bad_seal, c.replayed, c.joins_refused);
}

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
      keys(crypto::derive_run_keys(cfg.run_id, cfg.join_token)),
      chunks(detail::chunk_count_for(o.param_count, s.chunk_floats)),
      join_r(s.reader<covar_wire_Join>(s.t_join)),
      reply_w(s.writer<covar_wire_JoinReply>(s.t_reply)),
      ready_r(s.reader<covar_wire_Ready>(s.t_ready)),
      assign_w(s.writer<covar_wire_Assignment>(s.t_assign)),
      params_w(s.writer<covar_wire_ParamChunk>(s.t_params)),
      grad_r(s.reader<covar_wire_GradChunk>(s.t_grad)),
      control_w(s.writer<covar_wire_Control>(s.t_control)),
      ws(s.domain.participant()),
      join_o(keys[crypto::Topic::join]),
      ready_o(keys[crypto::Topic::ready]),
      grad_o(keys[crypto::Topic::grad]),
      reply_s(keys[crypto::Topic::reply], s.domain.guid()),
      assign_s(keys[crypto::Topic::assign], s.domain.guid()),
      params_s(keys[crypto::Topic::params], s.domain.guid()),
      control_s(keys[crypto::Topic::control], s.domain.guid()),
      gscratch(detail::kMaxSealedChunk) {
  if (cfg.join_token.empty()) fail("run {}: the coordinator needs a run secret (join token)", cfg.run_id);
  spdlog::info("run {}: traffic sealed with {}", cfg.run_id, crypto::cipher_name(crypto::preferred_cipher()));
  COVAR_ASSERT(o.shard_count > 0, "shard_count must be positive");
  if (chunks > 65535)
    fail("run {}: {} floats need {} chunks of {} bytes; raise dds.chunk_bytes", cfg.run_id, o.param_count, chunks,
         cfg.chunk_bytes);
  step_floats = o.param_count;
  step_chunks = chunks;
  ws.attach(join_r.read_condition(), kJoinData);
  ws.attach(ready_r.read_condition(), kReadyData);
  ws.attach(grad_r.read_condition(), kGradData);
  for (dds_entity_t e : {join_r.get(), reply_w.get(), assign_w.get(), params_w.get(), control_w.get()})
    ws.attach(e, kStatus);
  if (cfg.shared_memory && o.param_count > 0) {
    try {
      params_seg = detail::Segment::create("covar-params", 2 * detail::params_slot_stride(o.param_count));
    } catch (const Error& e) {  // the kernel refused: everything goes over DDS
      spdlog::warn("run {}: {}: workers on this host get everything over DDS", cfg.run_id, e.what());
    }
  }
  // Allocated and pre-faulted once: no per-step heap growth on the receive path.
  grads.assign(o.param_count * o.shard_count, 0.0f);
  send_buf.assign(detail::kMaxSealedChunk, 0);
  shards.resize(o.shard_count);
  for (auto& st : shards) st.have.assign(chunks, 0);
  total.have.assign(chunks, 0);
}

void CoordinatorLink::Impl::process(Clock::time_point now) {
  for (dds_entity_t e : {join_r.get(), reply_w.get(), assign_w.get(), params_w.get(), control_w.get()})
    detail::clear_status(e);
  dds_sample_info_t info;
  {
    detail::Scratch<covar_wire_Join> j;
    while (join_r.take(j.s, info)) on_join(j.s, join_r.sender(info.publication_handle), info.publication_handle, now);
  }
  {
    detail::Scratch<covar_wire_Ready> r;
    while (ready_r.take(r.s, info)) on_ready(r.s, ready_r.sender(info.publication_handle));
  }
  // Gradients first: what a worker sent before it left is still good.
  while (grad_r.take(gscratch.s, info)) on_grad(gscratch.s, grad_r.sender(info.publication_handle));
  check_liveliness();
  flush_replies(now);
  check_ready();
}

template <class T>
void CoordinatorLink::Impl::write(dds::Writer<T>& w, const T& m, const char* topic) {
  try {
    w.write(m);
  } catch (const Error& e) {
    std::vector<std::string> strangers;
    for (const dds::Guid& g : w.matched_participants()) {
      bool member = g == s.domain.guid();
      for (const auto& [id, rec] : workers) member = member || rec.guid == g;
      if (!member) {
        std::string hex;
        for (uint8_t b : g.v) hex += fmt::format("{:02x}", b);
        if (std::find(strangers.begin(), strangers.end(), hex) == strangers.end()) strangers.push_back(hex);
      }
    }
    if (strangers.empty()) throw;
    fail(
        "{} (topic {}); readers of participants that are not workers of this run are matched: "
        "{} (a process on this host that stalls the run?)",
        e.what(), topic, fmt::join(strangers, ", "));
  }
}

void CoordinatorLink::Impl::refuse(uint64_t nonce, const dds::Guid& to, const std::string& reason,
                                   Clock::time_point now, bool authenticated) {
  if (refused_nonces.size() >= kMaxRefusedNonces) {
    ++counters.joins_refused;  // counted, no longer answered
    return;
  }
  if (!refused_nonces.insert(nonce).second) return;  // answered once per nonce
  ++counters.joins_refused;
  // Who asked is unknown: its host and pid are in the sealed part.
  spdlog::warn("run {}: refused a Join (nonce {:016x}): {}", s.cfg.run_id, nonce, reason);
  PendingReply pr;
  pr.nonce = nonce;
  // The IDL bounds the clear field to 255 bytes; a sealed refusal carries the whole reason in its
  // body.
  pr.refusal = reason.size() <= 255 ? reason : reason.substr(0, 252) + "...";
  pr.authenticated = authenticated;
  if (authenticated) pr.body.assign(reason.begin(), reason.end());
  pr.to = to;
  pr.deadline = now + std::chrono::seconds(10);
  replies.push_back(std::move(pr));
}

void CoordinatorLink::Impl::on_join(const covar_wire_Join& j, const dds::Guid& from, dds_instance_handle_t join_pub,
                                    Clock::time_point now) {
  if (dds::get_str(j.run_id) != s.cfg.run_id) {
    ++counters.foreign_run;
    return;
  }
  if (from.empty()) return;  // its writer is already gone
  if (j.protocol_version != kProtocolVersion) {
    refuse(j.nonce, from,
           fmt::format("protocol version {} is not the coordinator's {}", j.protocol_version, kProtocolVersion), now);
    return;
  }
  auto ad = crypto::Ad(crypto::Topic::join).str(s.cfg.run_id).u64(j.nonce).u32(j.protocol_version);
  std::span<const uint8_t> plain;
  uint64_t seq = 0;
  auto sealed = detail::sealed_bytes(const_cast<covar_wire_Join&>(j).sealed);
  if (!join_o.open(sealed, ad.bytes(), from, plain, seq)) {
    // Only a holder of the run secret seals a Join that opens here, and only for its own
    // participant. The refusal is in clear: the worker cannot authenticate it.
    refuse(j.nonce, from, "the Join does not open: wrong run secret (join token)", now);
    return;
  }
  if (!join_o.fresh(from, j.nonce, seq)) {
    detail::count_sealed_drop(counters.replayed, s.cfg.run_id, "replayed");
    return;
  }
  crypto::BodyReader r(plain);
  std::string host = r.str(128);
  const auto pid = r.get<int64_t>();
  const auto threads = r.get<uint32_t>();
  const auto requested = r.get<int32_t>();
  const std::string fingerprint = r.str(2048);
  if (!r.done()) {
    ++counters.malformed;
    return;
  }
  const std::string build_diff = fingerprint_difference(opt.build_fingerprint, fingerprint);
  if (!build_diff.empty() && !opt.accept_build_mismatch) {
    refuse(j.nonce, from,
           "another build (the bitwise guarantee needs the same one; covar train "
           "--accept-build-mismatch admits it): " +
               build_diff,
           now, /*authenticated=*/true);
    return;
  }
  auto known = by_nonce.find(j.nonce);
  uint32_t id = 0;
  if (known != by_nonce.end()) {  // a repeated Join: answer again, identically
    id = known->second;
    if (workers.at(id).guid != from) {
      ++counters.unknown_sender;
      return;
    }
  } else {
    // The requested id is a preference: a worker restarted under its old id may arrive before
    // its predecessor's lease has expired. (Results do not depend on ids: shards are reduced in
    // shard order.)
    if (requested >= 0 && !workers.count(static_cast<uint32_t>(requested))) {
      id = static_cast<uint32_t>(requested);
    } else {
      while (workers.count(id)) ++id;
    }
    WorkerRec& w = workers[id];
    w.info = WorkerInfo{id, host, pid, threads};
    w.nonce = j.nonce;
    w.guid = from;
    w.join_pub = join_pub;
    w.challenge = crypto::random_u64();
    by_nonce.emplace(j.nonce, id);
    spdlog::info("run {}: admitted worker {} ({} pid {}, {} threads)", s.cfg.run_id, id, w.info.host, w.info.pid,
                 w.info.threads);
    if (!build_diff.empty()) {
      spdlog::warn("run {}: worker {} runs another build, admitted (--accept-build-mismatch): {}", s.cfg.run_id, id,
                   build_diff);
      events.mismatched.push_back({w.info, build_diff});
    }
  }
  PendingReply pr;
  pr.nonce = j.nonce;
  pr.to = from;
  pr.deadline = now + std::chrono::seconds(10);
  crypto::BodyWriter b(pr.body);
  b.put(id).put(uint64_t{opt.param_count}).put(static_cast<uint32_t>(s.chunk_floats));
  b.put(workers.at(id).challenge).str(opt.data_spec).str(opt.config_text);
  detail::write_ref(b, params_seg.ref());  // pid 0: no same-host bulk path
  replies.push_back(std::move(pr));
}

void CoordinatorLink::Impl::flush_replies(Clock::time_point now) {
  for (size_t i = 0; i < replies.size();) {
    PendingReply& pr = replies[i];
    bool sent = false;
    // A volatile writer delivers only to readers it has already matched: wait for the worker's.
    if (reply_w.matches_participant(pr.to)) {
      covar_wire_JoinReply m{};
      m.nonce = pr.nonce;
      dds::set_str(m.run_id, s.cfg.run_id);
      m.protocol_version = kProtocolVersion;
      dds::set_str(m.refusal, pr.refusal);
      std::vector<uint8_t> sealed;
      if (pr.refusal.empty() || pr.authenticated) {
        // The AEAD tag over the worker's nonce is the coordinator's proof of the secret.
        auto ad =
            crypto::Ad(crypto::Topic::reply).str(s.cfg.run_id).u64(pr.nonce).u32(kProtocolVersion).str(pr.refusal);
        reply_s.seal(pr.body, ad.bytes(), sealed);
      }
      detail::set_sealed(m.sealed, sealed);
      write(reply_w, m, "covar_join_reply");
      reply_w.unregister(&m);  // one instance per nonce: do not keep them
      sent = true;
    }
    if (sent || now > pr.deadline) {
      replies.erase(replies.begin() + static_cast<ptrdiff_t>(i));
    } else {
      ++i;
    }
  }
}

void CoordinatorLink::Impl::on_ready(const covar_wire_Ready& r, const dds::Guid& from) {
  if (dds::get_str(r.run_id) != s.cfg.run_id) {
    ++counters.foreign_run;
    return;
  }
  auto it = workers.find(r.worker_id);
  if (it == workers.end() || from != it->second.guid) {
    ++counters.unknown_sender;
    return;
  }
  auto ad = crypto::Ad(crypto::Topic::ready).str(s.cfg.run_id).u32(r.worker_id);
  std::span<const uint8_t> plain;
  if (!detail::open_fresh(ready_o, detail::sealed_bytes(const_cast<covar_wire_Ready&>(r).sealed), ad.bytes(), from,
                          r.worker_id, counters, s.cfg.run_id, plain))
    return;
  crypto::BodyReader b(plain);
  const auto nonce = b.get<uint64_t>();
  const auto challenge = b.get<uint64_t>();
  const auto mapped = b.get<uint8_t>();  // it mapped our parameter segment
  const detail::SegmentRef out = detail::read_ref(b);
  // The echo of our challenge is the worker's proof: fresh, and only readable with the secret.
  if (!b.done() || nonce != it->second.nonce || challenge != it->second.challenge) {
    ++counters.unknown_sender;
    return;
  }
  WorkerRec& w = it->second;
  if (w.state != State::admitted) return;
  w.state = State::ready_pending;
  // The same-host bulk path needs both directions: it mapped ours, we map its own.
  if (mapped == 1 && params_seg && !out.empty() && out.floats >= opt.param_count) {
    std::string why;
    if (auto seg = detail::Segment::open(out, &why)) {
      w.out = std::move(*seg);
      w.shared = true;
    } else {
      spdlog::warn(
          "run {}: worker {} ({} pid {}): its shared memory cannot be mapped ({}): it gets everything over DDS",
          s.cfg.run_id, r.worker_id, w.info.host, w.info.pid, why);
    }
  }
  spdlog::info("run {}: worker {}: bulk data {}", s.cfg.run_id, r.worker_id,
               w.shared ? "through shared memory (same host)" : "over DDS");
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
    if (shutdown_sent)
      spdlog::info("run {}: worker {} ({} pid {}) left after the shutdown", s.cfg.run_id, it->first,
                   it->second.info.host, it->second.info.pid);
    else
      spdlog::warn("run {}: worker {} ({} pid {}) is gone", s.cfg.run_id, it->first, it->second.info.host,
                   it->second.info.pid);
    if (it->second.state == State::ready) events.gone.push_back(it->first);
    join_r.forget(it->second.join_pub);
    // Events of this poll may point into its segment (its total): kept mapped until the next step.
    if (it->second.out) retired.push_back(std::move(it->second.out));
    for (auto& st : shards)
      if (st.worker == static_cast<int64_t>(it->first) && !st.complete) st.worker = -1;
    by_nonce.erase(it->second.nonce);
    it = workers.erase(it);
  }
}

void CoordinatorLink::Impl::on_grad(const covar_wire_GradChunk& g, const dds::Guid& from) {
  if (dds::get_str(g.run_id) != s.cfg.run_id) {
    ++counters.foreign_run;
    return;
  }
  // Only a ready worker's participant is worth opening for.
  auto w = workers.end();
  for (auto it = workers.begin(); it != workers.end(); ++it)
    if (it->second.guid == from && it->second.state == State::ready) w = it;
  if (from.empty() || w == workers.end()) {
    ++counters.unknown_sender;
    return;
  }
  auto ad = crypto::Ad(crypto::Topic::grad).str(s.cfg.run_id).u32(g.shard).u32(g.chunk);
  std::span<const uint8_t> plain;
  if (!detail::open_fresh(grad_o, detail::sealed_bytes(const_cast<covar_wire_GradChunk&>(g).sealed), ad.bytes(), from,
                          (uint64_t{g.shard} << 32) | g.chunk, counters, s.cfg.run_id, plain))
    return;
  crypto::BodyReader r(plain);
  if (g.chunk == detail::kReportChunk && g.shard == detail::kReducedShard) return on_unreachable(w->second, r);
  if (g.chunk == detail::kReportChunk) return on_report(g.shard, w->second, r);
  const detail::ChunkHeader h = detail::read_chunk_header(r);
  if (g.chunk == detail::kSharedChunk) {
    const detail::SegmentRef ref = detail::read_ref(r);
    if (!r.done() || g.shard != detail::kReducedShard) {
      ++counters.malformed;
      return;
    }
    return on_shared_total(w->second, h, ref);
  }
  const auto [step_of, worker_id, param_version, chunk_count, total_floats, sum, loss] = h;
  const std::span<const uint8_t> payload = r.rest();
  if (!r.ok() || payload.size() % sizeof(float) != 0) {
    ++counters.malformed;
    return;
  }
  const size_t n_floats = payload.size() / sizeof(float);
  if (worker_id != w->first) {
    ++counters.unknown_sender;
    return;
  }
  if (!step_started || step_of > step) {
    ++counters.future;
    return;
  }
  if (step_of < step) {
    ++counters.stale;
    return;
  }
  const size_t P = step_floats;
  const bool is_total = g.shard == detail::kReducedShard;
  if ((!is_total && g.shard >= opt.shard_count) || chunk_count != step_chunks || g.chunk >= chunk_count ||
      total_floats != P || n_floats != chunk_len(g.chunk, P, s.chunk_floats)) {
    ++counters.malformed;
    return;
  }
  if (detail::checksum_bytes(payload.data(), payload.size()) != sum) {
    ++counters.bad_checksum;
    return;
  }
  if (is_total != chain) {  // a chain's total without a chain, or a shard's gradient within one
    ++counters.unassigned;
    return;
  }
  // The chain's total goes where shard 0's gradient would: one of them is collected per step.
  ShardState& st = is_total ? total : shards[g.shard];
  const size_t slot = is_total ? 0 : g.shard;
  if (st.complete) {
    ++counters.duplicate;
    return;
  }
  if (st.worker != static_cast<int64_t>(worker_id)) {
    ++counters.unassigned;
    return;
  }
  if (param_version != st.version) {
    ++(param_version < st.version ? counters.stale : counters.malformed);
    return;
  }
  if (st.have[g.chunk]) {
    ++counters.duplicate;
    return;
  }
  if (st.received == 0) {
    st.loss = loss;
  } else if (!st.loss.same_bits(loss)) {
    ++counters.malformed;
    return;
  }
  const size_t cap = opt.param_count;
  float* dst = grads.data() + slot * cap + static_cast<size_t>(g.chunk) * s.chunk_floats;
  std::memcpy(dst, payload.data(), payload.size());
  traffic.grad_bytes_in += payload.size();
  st.have[g.chunk] = 1;
  if (++st.received == step_chunks) {
    st.complete = true;
    const std::span<const float> all(grads.data() + slot * cap, P);
    if (is_total)
      events.reduced.push_back(ReducedGradient{step, worker_id, st.version, all});
    else
      events.shards.push_back(ShardGradient{step, g.shard, worker_id, st.version, all, st.loss});
  }
}

// The chain's total in the last worker's segment: the same checks as a chunk of it over DDS, and
// the segment's stamp must be the one the sealed notice names; the sum is then read where it lies
// (it stays there until the worker's next assignment, which comes after the next begin_step()).
void CoordinatorLink::Impl::on_shared_total(WorkerRec& w, const detail::ChunkHeader& h, const detail::SegmentRef& ref) {
  const size_t P = step_floats;
  if (h.worker_id != w.info.worker_id) {
    ++counters.unknown_sender;
    return;
  }
  if (!step_started || h.step > step) {
    ++counters.future;
    return;
  }
  if (h.step < step) {
    ++counters.stale;
    return;
  }
  if (!w.shared || ref != w.out.ref() || h.total_floats != P || h.chunk_count != step_chunks) {
    ++counters.malformed;
    return;
  }
  if (!chain) {
    ++counters.unassigned;
    return;
  }
  if (total.complete) {
    ++counters.duplicate;
    return;
  }
  if (total.worker != static_cast<int64_t>(h.worker_id)) {
    ++counters.unassigned;
    return;
  }
  if (h.param_version != total.version) {
    ++(h.param_version < total.version ? counters.stale : counters.malformed);
    return;
  }
  if (total.received != 0) {  // some of it came over DDS: one way or the other
    ++counters.malformed;
    return;
  }
  // Not the sum announced (it cannot have changed since the notice: a member's mistake).
  if (!w.out.holds(0, h.checksum)) {
    ++counters.bad_checksum;
    return;
  }
  const std::span<const float> all(w.out.data(), P);
  traffic.grad_bytes_in += P * sizeof(float);
  traffic.shared_bytes += P * sizeof(float);
  total.complete = true;
  events.reduced.push_back(ReducedGradient{step, h.worker_id, total.version, all});
}

// A chain worker that cannot reach its next: step, worker id, parameter version, the next's id.
void CoordinatorLink::Impl::on_unreachable(const WorkerRec& w, crypto::BodyReader& r) {
  const auto step_of = r.get<uint64_t>();
  const auto worker_id = r.get<uint32_t>();
  r.get<uint64_t>();  // parameter version
  r.get<uint32_t>();  // the next worker
  if (!r.done()) {
    ++counters.malformed;
    return;
  }
  if (worker_id != w.info.worker_id) {
    ++counters.unknown_sender;
    return;
  }
  if (!step_started || step_of != step || !chain) {
    ++(step_of < step ? counters.stale : counters.unassigned);
    return;
  }
  events.unreachable.push_back(worker_id);
}

// A shard's report in a chain: step, worker id, parameter version, loss, non-finite flag.
void CoordinatorLink::Impl::on_report(uint32_t shard, const WorkerRec& w, crypto::BodyReader& r) {
  ShardReport rep;
  rep.step = r.get<uint64_t>();
  rep.shard = shard;
  rep.worker_id = r.get<uint32_t>();
  rep.param_version = r.get<uint64_t>();
  rep.loss = detail::read_loss(r);
  const auto flag = r.get<uint8_t>();
  if (!r.done() || flag > 1 || shard >= opt.shard_count) {
    ++counters.malformed;
    return;
  }
  rep.nonfinite = flag == 1;
  if (rep.worker_id != w.info.worker_id) {
    ++counters.unknown_sender;
    return;
  }
  if (!step_started || rep.step > step) {
    ++counters.future;
    return;
  }
  if (rep.step < step) {
    ++counters.stale;
    return;
  }
  ShardState& st = shards[shard];
  if (st.complete) {
    ++counters.duplicate;
    return;
  }
  if (!chain || st.worker != static_cast<int64_t>(rep.worker_id)) {
    ++counters.unassigned;
    return;
  }
  if (rep.param_version != st.version) {
    ++(rep.param_version < st.version ? counters.stale : counters.malformed);
    return;
  }
  st.complete = true;
  st.loss = rep.loss;
  events.reports.push_back(rep);
}

void CoordinatorLink::Impl::write_param_chunk(std::string_view run_id, uint64_t version, uint32_t chunk, uint32_t count,
                                              uint64_t total, const float* p, size_t n, uint64_t sum) {
  covar_wire_ParamChunk m{};
  m.chunk = chunk;
  dds::set_str(m.run_id, run_id);
  // The body goes straight into the send buffer and is sealed there: one copy of the floats.
  COVAR_ASSERT(n <= detail::kMaxChunkFloats, "chunk of {} floats", n);
  uint8_t* body = send_buf.data() + crypto::kHeaderBytes;
  detail::Packer b(body);
  b.put(version).put(count).put(total).put(sum).bytes(p, n * sizeof(float));
  auto ad = crypto::Ad(crypto::Topic::params).str(run_id).u32(chunk);
  const size_t len = params_s.seal_in_place(send_buf.data(), size_t(b.end() - body), ad.bytes());
  detail::set_sealed(m.sealed, send_buf.data(), len);
  write(params_w, m, "covar_params");
}

void CoordinatorLink::Impl::write_param_notice(uint64_t version, uint32_t slot, uint64_t floats, uint64_t stamp) {
  covar_wire_ParamChunk m{};
  m.chunk = detail::kSharedChunk;
  dds::set_str(m.run_id, s.cfg.run_id);
  std::vector<uint8_t> body, sealed;
  crypto::BodyWriter(body).put(version).put(slot).put(floats).put(stamp);
  params_s.seal(body, crypto::Ad(crypto::Topic::params).str(s.cfg.run_id).u32(m.chunk).bytes(), sealed);
  detail::set_sealed(m.sealed, sealed);
  write(params_w, m, "covar_params");
}

void CoordinatorLink::Impl::write_assignment(std::string_view run_id, uint32_t worker_id, uint64_t step_of,
                                             uint32_t stage, uint64_t param_version, std::span<const uint32_t> list,
                                             const ChainTail* chain_tail, JobTag job) {
  covar_wire_Assignment a{};
  a.worker_id = worker_id;
  dds::set_str(a.run_id, run_id);
  std::vector<uint8_t> body, sealed;
  crypto::BodyWriter b(body);
  b.put(step_of).put(stage).put(param_version).put(job.job).put(job.step).put(job.table_version);
  b.put(static_cast<uint32_t>(list.size()));
  b.bytes(list.data(), list.size() * sizeof(uint32_t));
  if (chain_tail) {
    b.put(chain_tail->prev).put(chain_tail->next);
    b.bytes(chain_tail->prev_guid.v.data(), 16).bytes(chain_tail->next_guid.v.data(), 16);
    b.put(uint8_t{chain_tail->next_shared ? detail::kChainNextShared : uint8_t{0}});
  }
  assign_s.seal(body, crypto::Ad(crypto::Topic::assign).str(run_id).u32(worker_id).bytes(), sealed);
  detail::set_sealed(a.sealed, sealed);
  write(assign_w, a, "covar_assignment");
}

void CoordinatorLink::Impl::write_control(std::string_view run_id, uint64_t seq, uint32_t kind, uint64_t step_of,
                                          std::string_view reason) {
  covar_wire_Control c{};
  dds::set_str(c.run_id, run_id);
  std::vector<uint8_t> body, sealed;
  crypto::BodyWriter b(body);
  b.put(seq).put(kind).put(step_of).str(reason.substr(0, 256));
  control_s.seal(body, crypto::Ad(crypto::Topic::control).str(run_id).bytes(), sealed);
  detail::set_sealed(c.sealed, sealed);
  write(control_w, c, "covar_control");
}

// ---------------------------------------------------------------------------------------------

CoordinatorLink::CoordinatorLink(const CommConfig& cfg, const CoordinatorOptions& opt)
    : impl_(std::make_unique<Impl>(cfg, opt)) {}
CoordinatorLink::~CoordinatorLink() {
  spdlog::info("run {}: coordinator link closed; dropped messages: {}", impl_->s.cfg.run_id,
               detail::describe(impl_->counters));
}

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
  const std::span<float> slot = stage_parameters(version, params.size());
  if (!slot.empty()) {
    // On the coordinator's threads (the workers wait for it): 1 MiB pieces.
    parallel_for_chunks(int64_t(params.size()), int64_t{1} << 18, [&](int64_t b, int64_t e) {
      std::memcpy(slot.data() + b, params.data() + b, size_t(e - b) * sizeof(float));
    });
  }
  send_staged(params, params.size());
  seal_staged();
}

std::span<float> CoordinatorLink::stage_parameters(uint64_t version, size_t floats) {
  Impl& m = *impl_;
  COVAR_ASSERT(!m.staged.open, "stage_parameters() while version {} is staged", m.staged.version);
  COVAR_ASSERT(floats <= m.opt.param_count, "stage_parameters: {} floats, capacity {}", floats, m.opt.param_count);
  // Workers on this host read the version from shared memory after a sealed notice; the others
  // (and every worker while none is ready) get the chunks over DDS.
  size_t shared = 0, other = 0;
  for (const auto& [id, w] : m.workers)
    if (w.state == Impl::State::ready) ++(w.shared ? shared : other);
  m.staged = {true, version, floats, -1, shared == 0 || other > 0, 0};
  if (shared == 0) return {};
  m.staged.slot = int(m.params_slot);
  m.params_slot ^= 1;
  m.params_seg.begin_write(m.staged.slot);
  return {m.params_seg.data() + size_t(m.staged.slot) * detail::params_slot_stride(m.opt.param_count), floats};
}

void CoordinatorLink::send_staged(std::span<const float> v, size_t end) {
  Impl& m = *impl_;
  Impl::Staged& st = m.staged;
  COVAR_ASSERT(st.open && v.size() >= st.floats && end <= st.floats, "send_staged: [0, {}) of {} staged floats", end,
               st.floats);
  if (!st.dds) return;
  const size_t cf = m.s.chunk_floats;
  const size_t upto = end == st.floats ? detail::chunk_count_for(st.floats, cf) : end / cf;  // wholly in [0, end)
  if (upto > st.chunks_sent) m.publish(st.version, v.first(st.floats), 0, st.chunks_sent, upto);
  st.chunks_sent = std::max(st.chunks_sent, upto);
}

size_t CoordinatorLink::staged_band() const {
  const Impl& m = *impl_;
  COVAR_ASSERT(m.staged.open, "staged_band() with nothing staged");
  return m.staged.dds ? m.s.chunk_floats : std::max<size_t>(m.staged.floats, 1);
}

void CoordinatorLink::seal_staged() {
  Impl& m = *impl_;
  Impl::Staged& st = m.staged;
  COVAR_ASSERT(st.open, "seal_staged() with nothing staged");
  const size_t chunks = detail::chunk_count_for(st.floats, m.s.chunk_floats);
  COVAR_ASSERT(!st.dds || st.chunks_sent == chunks, "seal_staged: {} chunks of version {} not sent",
               chunks - st.chunks_sent, st.version);
  if (st.slot >= 0) {
    m.write_param_notice(st.version, uint32_t(st.slot), st.floats, m.params_seg.end_write(st.slot));
    m.traffic.shared_bytes += st.floats * sizeof(float);
  }
  m.traffic.param_bytes_out += st.floats * sizeof(float);
  st.open = false;
}

void CoordinatorLink::drop_staged() {
  Impl& m = *impl_;
  Impl::Staged& st = m.staged;
  if (!st.open) return;
  // What went over DDS went (the next publication counts its own bytes again).
  m.traffic.param_bytes_out += std::min(st.chunks_sent * m.s.chunk_floats, st.floats) * sizeof(float);
  // The slot keeps a zero stamp (begin_write) and no notice names it; the next publication
  // writes it again, leaving the other slot, which workers may still read, alone.
  if (st.slot >= 0) m.params_slot = uint32_t(st.slot);
  st.open = false;
}

void CoordinatorLink::publish_table(uint64_t version, std::span<const float> table) {
  Impl& m = *impl_;
  COVAR_ASSERT(detail::chunk_count_for(table.size(), m.s.chunk_floats) < detail::kTableKey, "publish_table: {} floats",
               table.size());
  m.traffic.table_bytes_out += m.publish(version, table, detail::kTableKey);
}

uint64_t CoordinatorLink::Impl::publish(uint64_t version, std::span<const float> v, uint32_t key_bits, size_t first,
                                        size_t last) {
  const size_t cf = s.chunk_floats;
  const size_t n_chunks = detail::chunk_count_for(v.size(), cf);
  last = std::min(last, n_chunks);
  for (size_t i = first; i < last; ++i) {
    const size_t n = chunk_len(i, v.size(), cf);
    const float* p = v.data() + i * cf;
    write_param_chunk(s.cfg.run_id, version, static_cast<uint32_t>(i) | key_bits, static_cast<uint32_t>(n_chunks),
                      v.size(), p, n, detail::checksum(p, n));
  }
  return v.size() * sizeof(float);
}

void CoordinatorLink::begin_step(uint64_t step, size_t grad_floats) {
  Impl& m = *impl_;
  COVAR_ASSERT(!m.step_started || step > m.step, "begin_step({}) after step {}", step, m.step);
  if (grad_floats == 0) grad_floats = m.opt.param_count;
  COVAR_ASSERT(grad_floats <= m.opt.param_count, "begin_step: {} floats, capacity {}", grad_floats, m.opt.param_count);
  m.step_floats = grad_floats;
  m.step_chunks = detail::chunk_count_for(grad_floats, m.s.chunk_floats);
  m.step = step;
  m.step_started = true;
  m.retired.clear();
  for (auto& st : m.shards) st.reset();
  m.total.reset();
  m.chain = false;
  m.events.shards.clear();  // their spans point into buffers that are about to be reused
  m.events.reports.clear();
  m.events.reduced.clear();
}

bool CoordinatorLink::assign_chain(uint32_t stage, uint64_t param_version, std::span<const ChainPart> parts,
                                   JobTag job) {
  Impl& m = *impl_;
  COVAR_ASSERT(m.step_started, "assign_chain() before begin_step()");
  COVAR_ASSERT(!parts.empty() && parts.front().first == 0 && parts.back().end == m.opt.shard_count,
               "a chain must cover the step's shards");
  for (size_t i = 0; i < parts.size(); ++i) {
    COVAR_ASSERT(parts[i].first < parts[i].end && (i == 0 || parts[i].first == parts[i - 1].end),
                 "chain ranges must be contiguous and non-empty");
    auto w = m.workers.find(parts[i].worker_id);
    if (w == m.workers.end() || w->second.state != Impl::State::ready) return false;
  }
  m.chain = true;
  m.total.worker = parts.back().worker_id;
  m.total.version = param_version;
  for (size_t i = 0; i < parts.size(); ++i) {
    std::vector<uint32_t> list;
    for (uint32_t sh = parts[i].first; sh < parts[i].end; ++sh) {
      Impl::ShardState& st = m.shards[sh];
      st.worker = parts[i].worker_id;
      st.version = param_version;
      list.push_back(sh);
    }
    Impl::ChainTail t;
    const Impl::WorkerRec& self = m.workers.at(parts[i].worker_id);
    if (i > 0) t.prev = parts[i - 1].worker_id, t.prev_guid = m.workers.at(parts[i - 1].worker_id).guid;
    if (i + 1 < parts.size()) {
      const Impl::WorkerRec& nx = m.workers.at(parts[i + 1].worker_id);
      t.next = parts[i + 1].worker_id, t.next_guid = nx.guid;
      t.next_shared = self.shared && nx.shared;  // both on this host: they can map each other's
    } else {
      t.next_shared = self.shared;  // the total, to us
    }
    m.write_assignment(m.s.cfg.run_id, parts[i].worker_id, m.step, stage, param_version, list, &t, job);
  }
  return true;
}

void CoordinatorLink::abandon_chain() {
  Impl& m = *impl_;
  if (!m.chain) return;
  m.chain = false;
  for (auto& st : m.shards) st.reset();
  m.total.reset();
  m.events.reports.clear();
  m.events.reduced.clear();
}

bool CoordinatorLink::assign(uint32_t worker_id, uint32_t stage, uint64_t param_version,
                             std::span<const uint32_t> shard_list, JobTag job) {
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
  m.write_assignment(m.s.cfg.run_id, worker_id, m.step, stage, param_version, list, nullptr, job);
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
  if (kind == ControlKind::shutdown) m.shutdown_sent = true;
  m.write_control(m.s.cfg.run_id, ++m.control_seq, static_cast<uint32_t>(kind), step, reason);
}

const Traffic& CoordinatorLink::traffic() const {
  return impl_->traffic;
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
