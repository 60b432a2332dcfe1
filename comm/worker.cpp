// The worker's end of the protocol (docs/protocol.md).
#include <unistd.h>

#include <cstring>

#include "comm/links.h"
#include "core/bytes.h"
#include "core/error.h"
#include "core/log.h"

namespace covar::comm {

using detail::chunk_len;
using Clock = dds::Clock;

namespace {
enum Attach : dds_attach_t { kReplyData = 1, kAssignData, kParamsData, kControlData, kStatus, kFoldData };

// A clear refusal cannot be authenticated (the coordinator could not open our Join, so it has no
// key in common with us); anyone could send one. Give up on it only when no sealed reply came
// for this long after it.
constexpr auto kRefusalGrace = std::chrono::seconds(5);

std::string host_name() {
  char buf[256] = {};
  if (gethostname(buf, sizeof buf - 1) != 0) return "unknown";
  return buf;
}
}  // namespace

WorkerLink::Impl::Impl(const CommConfig& cfg, const WorkerOptions& o)
    : s(cfg),
      opt(o),
      keys(crypto::derive_run_keys(cfg.run_id, cfg.join_token)),
      nonce(crypto::random_u64()),
      join_w(s.writer<covar_wire_Join>(s.t_join)),
      reply_r(s.reader<covar_wire_JoinReply>(s.t_reply)),
      ready_w(s.writer<covar_wire_Ready>(s.t_ready)),
      assign_r(s.reader<covar_wire_Assignment>(s.t_assign)),
      params_r(s.reader<covar_wire_ParamChunk>(s.t_params)),
      grad_w(s.writer<covar_wire_GradChunk>(s.t_grad)),
      control_r(s.reader<covar_wire_Control>(s.t_control)),
      ws_join(s.domain.participant()),
      ws_next(s.domain.participant()),
      ws_params(s.domain.participant()),
      ws_fold(s.domain.participant()),
      reply_o(keys[crypto::Topic::reply]),
      assign_o(keys[crypto::Topic::assign]),
      params_o(keys[crypto::Topic::params]),
      control_o(keys[crypto::Topic::control]),
      fold_o(keys[crypto::Topic::fold]),
      join_s(keys[crypto::Topic::join], s.domain.guid()),
      ready_s(keys[crypto::Topic::ready], s.domain.guid()),
      grad_s(keys[crypto::Topic::grad], s.domain.guid()),
      fold_s(keys[crypto::Topic::fold], s.domain.guid()),
      send_buf(detail::kMaxSealedChunk, 0),
      fscratch(detail::kMaxSealedChunk),
      pscratch(detail::kMaxSealedChunk) {
  ws_join.attach(reply_r.read_condition(), kReplyData);
  for (dds_entity_t e :
       {join_w.get(), reply_r.get(), ready_w.get(), assign_r.get(), params_r.get(), grad_w.get(), control_r.get()})
    ws_join.attach(e, kStatus);  // an entity may be attached to several waitsets
  ws_next.attach(assign_r.read_condition(), kAssignData);
  ws_next.attach(control_r.read_condition(), kControlData);
  ws_next.attach(control_r.get(), kStatus);  // (and the fold reader's data, once it exists: join())
  ws_params.attach(params_r.read_condition(), kParamsData);
  ws_params.attach(params_r.get(), kStatus);
  ws_fold.attach(assign_r.read_condition(), kAssignData);
  ws_fold.attach(control_r.read_condition(), kControlData);
  ws_fold.attach(control_r.get(), kStatus);
}

dds::Writer<covar_wire_GradChunk>& WorkerLink::Impl::fold_writer(uint32_t to) {
  auto it = fold_out.find(to);
  if (it == fold_out.end()) {
    FoldOut o;
    o.topic = s.fold_topic(to);
    o.w = std::make_unique<dds::Writer<covar_wire_GradChunk>>(s.writer<covar_wire_GradChunk>(o.topic));
    ws_fold.attach(o.w->get(), kStatus);
    it = fold_out.emplace(to, std::move(o)).first;
  }
  return *it->second.w;
}

namespace {
void clear_all(WorkerLink::Impl& m) {
  for (dds_entity_t e : {m.join_w.get(), m.reply_r.get(), m.ready_w.get(), m.assign_r.get(), m.params_r.get(),
                         m.grad_w.get(), m.control_r.get()})
    detail::clear_status(e);
  for (auto& [id, o] : m.fold_out) detail::clear_status(o.w->get());
  if (m.fold_r) detail::clear_status(m.fold_r->get());
}
}  // namespace

void WorkerLink::Impl::write_join() {
  covar_wire_Join j{};
  j.nonce = nonce;
  dds::set_str(j.run_id, s.cfg.run_id);
  j.protocol_version = kProtocolVersion;
  std::vector<uint8_t> body, sealed;
  crypto::BodyWriter b(body);
  b.str(host_name().substr(0, 128)).put(int64_t{getpid()}).put(opt.threads).put(opt.requested_id);
  b.str(opt.build_fingerprint.substr(0, 2048));
  auto ad = crypto::Ad(crypto::Topic::join).str(s.cfg.run_id).u64(nonce).u32(kProtocolVersion);
  join_s.seal(body, ad.bytes(), sealed);
  detail::set_sealed(j.sealed, sealed);
  join_w.write(j);
}

void WorkerLink::Impl::check_coordinator() {
  if (!admitted || !coord_alive) return;
  // Gone when its Control writer is no longer matched: at once on a clean exit, at lease expiry
  // on a crash.
  if (!control_r.matches_participant(coord)) {
    coord_alive = false;
    spdlog::warn("run {}: the coordinator is gone", s.cfg.run_id);
  }
}

void WorkerLink::Impl::on_control(covar_wire_Control& c, const dds::Guid& from) {
  if (dds::get_str(c.run_id) != s.cfg.run_id) {
    ++counters.foreign_run;
    return;
  }
  if (from.empty() || from != coord) {
    ++counters.unknown_sender;
    return;
  }
  std::span<const uint8_t> plain;
  if (!detail::open_fresh(control_o, detail::sealed_bytes(c.sealed),
                          crypto::Ad(crypto::Topic::control).str(s.cfg.run_id).bytes(), coord, 0, counters,
                          s.cfg.run_id, plain))
    return;
  crypto::BodyReader r(plain);
  const auto cseq = r.get<uint64_t>();
  const auto kind = r.get<uint32_t>();
  const auto step = r.get<uint64_t>();
  std::string reason = r.str(256);
  if (!r.done() || kind > static_cast<uint32_t>(ControlKind::checkpoint)) {
    ++counters.malformed;
    return;
  }
  if (cseq <= last_control_seq) {
    ++counters.duplicate;
    return;
  }
  last_control_seq = cseq;
  WorkerEvent e;
  e.kind = WorkerEvent::Kind::control;
  e.control = Control{static_cast<ControlKind>(kind), step, std::move(reason)};
  pending.push_back(std::move(e));
}

void WorkerLink::Impl::on_assignment(covar_wire_Assignment& a, const dds::Guid& from) {
  if (dds::get_str(a.run_id) != s.cfg.run_id) {
    ++counters.foreign_run;
    return;
  }
  if (a.worker_id != adm.worker_id) return;  // another worker's (not opened)
  if (from.empty() || from != coord) {
    ++counters.unknown_sender;
    return;
  }
  std::span<const uint8_t> plain;
  if (!detail::open_fresh(assign_o, detail::sealed_bytes(a.sealed),
                          crypto::Ad(crypto::Topic::assign).str(s.cfg.run_id).u32(a.worker_id).bytes(), coord,
                          a.worker_id, counters, s.cfg.run_id, plain))
    return;
  crypto::BodyReader r(plain);
  WorkerEvent e;
  e.kind = WorkerEvent::Kind::assignment;
  e.assignment.step = r.get<uint64_t>();
  e.assignment.stage = r.get<uint32_t>();
  e.assignment.param_version = r.get<uint64_t>();
  e.assignment.job = r.get<uint32_t>();
  e.assignment.job_step = r.get<uint64_t>();
  e.assignment.table_version = r.get<uint64_t>();
  const auto n = r.get<uint32_t>();
  const std::span<const uint8_t> rest = r.rest();
  const size_t list_bytes = size_t{n} * sizeof(uint32_t);
  // The shard list, then (a chain assignment) the neighbours.
  if (!r.ok() || (rest.size() != list_bytes && rest.size() != list_bytes + detail::kChainTailBytes)) {
    ++counters.malformed;
    return;
  }
  const std::span<const uint8_t> list = rest.first(list_bytes);
  dds::Guid prev_guid, next_guid;
  if (rest.size() > list_bytes) {
    crypto::BodyReader t(rest.subspan(list_bytes));
    e.assignment.chain = true;
    e.assignment.prev = t.get<int64_t>();
    e.assignment.next = t.get<int64_t>();
    const std::span<const uint8_t> g = t.rest();
    std::memcpy(prev_guid.v.data(), g.data(), 16);
    std::memcpy(next_guid.v.data(), g.data() + 16, 16);
    const uint8_t flags = g[32];
    e.assignment.next_shared = (flags & detail::kChainNextShared) != 0;
    bool contiguous = n > 0;
    for (uint32_t i = 1; contiguous && i < n; ++i)
      contiguous = load_le<uint32_t>(list.data() + 4 * i) == load_le<uint32_t>(list.data() + 4 * (i - 1)) + 1;
    if (!contiguous || e.assignment.prev < -1 || e.assignment.next < -1 || e.assignment.prev > UINT32_MAX ||
        e.assignment.next > UINT32_MAX || (e.assignment.prev >= 0) == prev_guid.empty() ||
        (e.assignment.next >= 0) == next_guid.empty() || (flags & ~detail::kChainNextShared) != 0 ||
        (e.assignment.next_shared && !out_seg)) {
      ++counters.malformed;
      return;
    }
  }
  if (any_step && e.assignment.step < last_step) {
    ++counters.stale;
    return;
  }
  last_step = e.assignment.step;
  any_step = true;
  if (e.assignment.chain) {
    chain_step = e.assignment.step;
    chain_prev = prev_guid;
    chain_next = next_guid;
    chain_next_shared = e.assignment.next_shared;
  }
  e.assignment.shards.resize(n);
  if (n > 0) std::memcpy(e.assignment.shards.data(), list.data(), list.size());
  pending.push_back(std::move(e));
}

void WorkerLink::Impl::process_control_and_assignments() {
  clear_all(*this);
  dds_sample_info_t info;
  {
    detail::Scratch<covar_wire_Control> c;
    while (control_r.take(c.s, info)) on_control(c.s, control_r.sender(info.publication_handle));
  }
  {
    detail::Scratch<covar_wire_Assignment> a;
    while (assign_r.take(a.s, info)) on_assignment(a.s, assign_r.sender(info.publication_handle));
  }
  {
    detail::Scratch<covar_wire_JoinReply> r;  // replies to other workers' joins
    while (reply_r.take(r.s, info)) {
    }
  }
  drain_params();
  check_coordinator();
  if (admitted && !coord_alive && !coord_gone_reported) {
    coord_gone_reported = true;
    WorkerEvent e;
    e.kind = WorkerEvent::Kind::coordinator_gone;
    pending.push_back(std::move(e));
  }
}

void WorkerLink::Impl::drain_params() {
  if (!params.dest) return;
  dds_sample_info_t info;
  while (params_r.take(pscratch.s, info)) on_param_chunk(pscratch.s, params_r.sender(info.publication_handle));
}

void WorkerLink::Impl::attach(detail::Assembly& a, std::span<float> d) {
  if (!params_in_next) {
    ws_next.attach(params_r.read_condition(), kParamsData);
    params_in_next = true;
  }
  a.attach(d.data(), d.size(), s.chunk_floats);
}

ParamStatus WorkerLink::Impl::receive(detail::Assembly& a, int64_t want, Millis timeout) {
  const auto deadline = Clock::now() + timeout;
  dds_sample_info_t info;
  for (;;) {
    while (!a.settled(want) && params_r.take(pscratch.s, info))
      on_param_chunk(pscratch.s, params_r.sender(info.publication_handle));
    if (const auto done = a.settled(want)) return *done ? ParamStatus::complete : ParamStatus::superseded;
    check_coordinator();
    if (!coord_alive) return ParamStatus::coordinator_gone;
    if (Clock::now() >= deadline) return ParamStatus::timeout;
    ws_params.wait_until(deadline);
    clear_all(*this);
  }
}

// Returns whether the chunk was used.
bool WorkerLink::Impl::on_param_chunk(covar_wire_ParamChunk& c, const dds::Guid& from) {
  if (dds::get_str(c.run_id) != s.cfg.run_id) {
    ++counters.foreign_run;
    return false;
  }
  if (from.empty() || from != coord) {
    ++counters.unknown_sender;
    return false;
  }
  std::span<const uint8_t> plain;
  if (!detail::open_fresh(params_o, detail::sealed_bytes(c.sealed),
                          crypto::Ad(crypto::Topic::params).str(s.cfg.run_id).u32(c.chunk).bytes(), coord, c.chunk,
                          counters, s.cfg.run_id, plain))
    return false;
  crypto::BodyReader r(plain);
  if (c.chunk == detail::kSharedChunk) return on_param_notice(r);
  const auto version = r.get<uint64_t>();
  const auto chunk_count = r.get<uint32_t>();
  const auto P = r.get<uint64_t>();
  const auto sum = r.get<uint64_t>();
  const std::span<const uint8_t> payload = r.rest();
  detail::Assembly& a = (c.chunk & detail::kTableKey) ? table : params;
  const uint32_t chunk = c.chunk & ~detail::kTableKey;
  if (!r.ok() || !a.dest || P > a.capacity || chunk_count != detail::chunk_count_for(P, s.chunk_floats) ||
      chunk >= chunk_count || payload.size() != chunk_len(chunk, P, s.chunk_floats) * 4) {
    ++counters.malformed;
    return false;
  }
  if (detail::checksum_bytes(payload.data(), payload.size()) != sum) {
    ++counters.bad_checksum;
    return false;
  }
  const auto v = static_cast<int64_t>(version);
  if (!a.is_new(v, counters)) return false;
  if (v > a.asm_version) {  // a newer version: (re)start assembling it; dest no longer holds the old
    a.asm_version = v;
    a.asm_floats = P;
    a.complete_version = -1;
    a.view = nullptr;
    std::fill(a.have.begin(), a.have.end(), 0);
    a.received = 0;
  } else if (P != a.asm_floats) {  // chunks of one version disagree on its size
    ++counters.malformed;
    return false;
  }
  if (a.have[chunk]) {
    ++counters.duplicate;
    return false;
  }
  std::memcpy(a.dest + static_cast<size_t>(chunk) * s.chunk_floats, payload.data(), payload.size());
  a.have[chunk] = 1;
  if (++a.received == chunk_count) {
    a.complete_version = a.asm_version;
    a.complete_floats = a.asm_floats;
    a.asm_version = -1;
  }
  return true;
}

// Version, slot, floats, stamp: the slot's stamp in the coordinator's segment must be the one the
// seal vouches for (0 is never one: a slot being written), and the version is then used where it
// lies (the coordinator writes the two slots in turn).
bool WorkerLink::Impl::on_param_notice(crypto::BodyReader& r) {
  const auto version = r.get<uint64_t>();
  const auto slot = r.get<uint32_t>();
  const auto P = r.get<uint64_t>();
  const auto stamp = r.get<uint64_t>();
  detail::Assembly& a = params;
  if (!r.done() || !a.dest || !coord_seg || slot > 1 || P > a.capacity || P > adm.param_count) {
    ++counters.malformed;
    return false;
  }
  const auto v = static_cast<int64_t>(version);
  if (!a.is_new(v, counters)) return false;
  const float* src = coord_seg.data() + size_t(slot) * detail::params_slot_stride(adm.param_count);
  if (!coord_seg.holds(int(slot), stamp)) {  // already overwritten by a later publication (or being so)
    ++counters.bad_checksum;
    return false;
  }
  // Used where it lies: the coordinator writes this slot again only two publications later, when
  // this version's round is over and whatever is still computed from it is dropped as stale.
  a.view = src;
  a.asm_version = -1;
  std::fill(a.have.begin(), a.have.end(), 0);
  a.received = 0;
  a.complete_version = v;
  a.complete_floats = P;
  return true;
}

WorkerLink::Impl::ReplyOutcome WorkerLink::Impl::on_reply(covar_wire_JoinReply& r, const dds::Guid& from) {
  const std::string& run = s.cfg.run_id;
  if (r.nonce != nonce) return {};  // another worker's reply
  if (dds::get_str(r.run_id) != run) {
    ++counters.foreign_run;
    return {};
  }
  const std::string why(dds::get_str(r.refusal));
  auto ad = crypto::Ad(crypto::Topic::reply).str(run).u64(r.nonce).u32(r.protocol_version).str(why);
  std::span<const uint8_t> plain;
  uint64_t seq = 0;
  const bool opens = !from.empty() && r.sealed._length > 0 &&
                     reply_o.open(detail::sealed_bytes(r.sealed), ad.bytes(), from, plain, seq);
  if (!why.empty()) {
    // Sealed: the coordinator itself refuses (another build); believed at once. Clear: could be
    // anyone's, so believed only if no admission comes within the grace time.
    if (opens)
      fail("run {}: the coordinator refused this worker: {}", run,
           plain.empty() ? why : std::string(plain.begin(), plain.end()));
    return {Reply::clear_refusal, why};
  }
  if (!opens) {
    // forged: not from a holder of the secret, or not for this Join
    detail::count_sealed_drop(counters.bad_seal, run, "JoinReply does not open (bad_seal)");
    return {};
  }
  crypto::BodyReader b(plain);
  const auto id = b.get<uint32_t>();
  const auto param_count = b.get<uint64_t>();
  const auto chunk_floats = b.get<uint32_t>();
  const auto their_challenge = b.get<uint64_t>();
  std::string data_spec = b.str(plain.size());
  std::string config_text = b.str(plain.size());
  const detail::SegmentRef seg = detail::read_ref(b);
  // 2^34 floats (64 GiB) bounds what the chunk bookkeeping allocates for any reply.
  if (!b.done() || r.protocol_version != kProtocolVersion || param_count > (uint64_t{1} << 34)) {
    ++counters.malformed;
    return {};
  }
  if (chunk_floats != s.chunk_floats)
    fail("run {}: the coordinator uses dds.chunk_bytes = {}, this worker {}; use the same DDS settings", run,
         uint64_t{chunk_floats} * 4, s.chunk_floats * 4);
  coord = from;
  challenge = their_challenge;
  adm.worker_id = id;
  adm.param_count = param_count;
  adm.chunk_floats = chunk_floats;
  adm.config_text = std::move(config_text);
  adm.data_spec = std::move(data_spec);
  offered = seg;
  return {Reply::admitted, {}};
}

// ---------------------------------------------------------------------------------------------

WorkerLink::WorkerLink(const CommConfig& cfg, const WorkerOptions& opt) : impl_(std::make_unique<Impl>(cfg, opt)) {}
WorkerLink::~WorkerLink() {
  // Fold messages kept for a chain wait that never came are dropped too: counted as a later wait
  // would have counted them (a stranger's as unknown_sender, the predecessor's as stale).
  Impl& m = *impl_;
  try {
    if (m.admitted) m.drain_folds();
  } catch (const std::exception& e) {  // a destructor: the counts are only for the log line
    spdlog::warn("run {}: reading the last fold messages at close: {}", m.s.cfg.run_id, e.what());
  }
  for (const Impl::StashedFold& k : m.fold_stash)
    ++(k.from == m.chain_prev ? m.counters.stale : m.counters.unknown_sender);
  spdlog::info("run {}: worker link closed; dropped messages: {}", m.s.cfg.run_id, detail::describe(m.counters));
}

Admission WorkerLink::join(Millis timeout) {
  Impl& m = *impl_;
  COVAR_ASSERT(!m.admitted, "join() twice");
  const auto deadline = Clock::now() + timeout;
  const std::string& run = m.s.cfg.run_id;
  auto timed_out = [&](const char* what) {
    fail(
        "run {}: {} within {} ms (is the coordinator running with this run id and DDS config? "
        "domain {})",
        run, what, timeout.count(), m.s.domain_id);
  };
  // 1. A coordinator must be there to hear us.
  while (!(m.join_w.matched_count() > 0 && m.reply_r.matched_count() > 0)) {
    if (Clock::now() >= deadline) timed_out("no coordinator found");
    m.ws_join.wait_until(deadline);
    clear_all(m);
  }
  // 2. Join, repeated every second until answered (the coordinator answers repeats identically).
  //    Only a reply sealed by a holder of the run secret, for our nonce, is an answer.
  m.write_join();
  auto resend = Clock::now() + std::chrono::seconds(1);
  std::string refusal;  // the last clear refusal (unauthenticated)
  Clock::time_point refused_at{};
  bool answered = false;
  while (!answered) {
    dds_sample_info_t info;
    detail::Scratch<covar_wire_JoinReply> r;
    while (!answered && m.reply_r.take(r.s, info)) {
      const auto got = m.on_reply(r.s, m.reply_r.sender(info.publication_handle));
      if (got.kind == Impl::Reply::clear_refusal) {
        if (refusal.empty()) refused_at = Clock::now();
        refusal = got.refusal;
      }
      answered = got.kind == Impl::Reply::admitted;
    }
    if (answered) break;
    auto now = Clock::now();
    if (!refusal.empty() && now >= refused_at + kRefusalGrace)
      fail("run {}: the coordinator refused this worker: {} (a clear refusal; no sealed reply came)", run, refusal);
    if (now >= deadline) {
      if (!refusal.empty()) fail("run {}: the coordinator refused this worker: {}", run, refusal);
      timed_out("no answer to Join");
    }
    if (now >= resend) {
      m.write_join();
      resend = now + std::chrono::seconds(1);
    }
    auto wake = std::min(deadline, resend);
    if (!refusal.empty()) wake = std::min(wake, refused_at + kRefusalGrace);
    m.ws_join.wait_until(wake);
    clear_all(m);
  }
  // 3. Ready handshake: every topic matched with the coordinator's participant, both ways as
  //    far as we can see; the coordinator checks its side before it uses us.
  auto matched = [&] {
    return m.params_r.matches_participant(m.coord) && m.assign_r.matches_participant(m.coord) &&
           m.control_r.matches_participant(m.coord) && m.grad_w.matches_participant(m.coord) &&
           m.ready_w.matches_participant(m.coord);
  };
  while (!matched()) {
    if (Clock::now() >= deadline) timed_out("the coordinator's topics did not match");
    m.ws_join.wait_until(deadline);
    clear_all(m);
  }
  // The same-host bulk path: the coordinator's segment maps only on its host, for its user.
  if (!m.offered.empty() && m.offered.floats >= 2 * detail::params_slot_stride(m.adm.param_count) &&
      m.adm.param_count > 0) {
    std::string why;
    if (auto seg = detail::Segment::open(m.offered, &why)) {
      m.coord_seg = std::move(*seg);
      try {
        m.out_seg = detail::Segment::create("covar-sum", m.adm.param_count);
      } catch (const Error& e) {
        spdlog::warn("run {}: {}: everything goes over DDS", run, e.what());
        m.coord_seg = {};
      }
    } else {
      spdlog::info("run {}: the coordinator's shared memory does not map here ({}): everything goes over DDS", run,
                   why);
    }
  }
  covar_wire_Ready rd{};
  rd.worker_id = m.adm.worker_id;
  dds::set_str(rd.run_id, run);
  {
    // Our proof: the coordinator's challenge, which only a holder of the secret could read.
    std::vector<uint8_t> body, sealed;
    crypto::BodyWriter w(body);
    w.put(m.nonce).put(m.challenge).put(uint8_t{m.coord_seg ? uint8_t{1} : uint8_t{0}});
    detail::write_ref(w, m.out_seg.ref());
    m.ready_s.seal(body, crypto::Ad(crypto::Topic::ready).str(run).u32(rd.worker_id).bytes(), sealed);
    detail::set_sealed(rd.sealed, sealed);
    m.ready_w.write(rd);
  }
  // Our fold topic's reader, before the coordinator can put us in a chain.
  m.fold_in = m.s.fold_topic(m.adm.worker_id);
  m.fold_r = std::make_unique<dds::Reader<covar_wire_GradChunk>>(m.s.reader<covar_wire_GradChunk>(m.fold_in));
  m.ws_fold.attach(m.fold_r->read_condition(), kFoldData);
  m.ws_next.attach(m.fold_r->read_condition(), kFoldData);  // next() drains what comes outside a chain
  m.admitted = true;
  m.coord_alive = true;
  m.chunks = detail::chunk_count_for(m.adm.param_count, m.s.chunk_floats);
  spdlog::info("run {}: joined as worker {} (domain {})", run, m.adm.worker_id, m.s.domain_id);
  return m.adm;
}

void WorkerLink::Impl::drain_folds() {
  if (!fold_r) return;
  dds_sample_info_t info;
  const size_t max_kept = 2 * std::max<size_t>(chunks, 4);
  while (fold_r->take(fscratch.s, info)) {
    const dds::Guid from = fold_r->sender(info.publication_handle);
    if (dds::get_str(fscratch.s.run_id) != s.cfg.run_id) {
      ++counters.foreign_run;
      continue;
    }
    if (from.empty()) {
      ++counters.unknown_sender;
      continue;
    }
    const auto b = detail::sealed_bytes(fscratch.s.sealed);
    fold_stash.push_back({from, fscratch.s.shard, fscratch.s.chunk, std::vector<uint8_t>(b.begin(), b.end())});
    if (fold_stash.size() > max_kept) {
      fold_stash.pop_front();
      ++counters.stale;
    }
  }
}

WorkerEvent WorkerLink::next(Millis timeout) {
  Impl& m = *impl_;
  COVAR_ASSERT(m.admitted, "next() before join()");
  const auto deadline = Clock::now() + timeout;
  for (;;) {
    m.process_control_and_assignments();
    m.drain_folds();
    if (!m.pending.empty()) {
      WorkerEvent e = std::move(m.pending.front());
      m.pending.pop_front();
      return e;
    }
    if (Clock::now() >= deadline) return {};
    m.ws_next.wait_until(deadline);
  }
}

ParamStatus WorkerLink::receive_parameters(uint64_t version, std::span<float> dest, Millis timeout) {
  Impl& m = *impl_;
  COVAR_ASSERT(m.admitted, "receive_parameters() before join()");
  COVAR_ASSERT(dest.size() == m.adm.param_count, "receive_parameters: a buffer of {} floats, expected {}", dest.size(),
               m.adm.param_count);
  m.attach(m.params, dest);
  return m.receive(m.params, static_cast<int64_t>(version), timeout);
}

void WorkerLink::attach_parameters(std::span<float> dest) {
  Impl& m = *impl_;
  COVAR_ASSERT(m.admitted, "attach_parameters() before join()");
  COVAR_ASSERT(dest.size() == m.adm.param_count, "attach_parameters: {} floats, expected {}", dest.size(),
               m.adm.param_count);
  m.attach(m.params, dest);
}

std::span<const float> WorkerLink::parameters() const {
  const detail::Assembly& a = impl_->params;
  if (a.complete_version < 0) return {};
  return {a.complete_data(), size_t(a.complete_floats)};
}

int64_t WorkerLink::parameters_version() const {
  return impl_->params.complete_version;
}
size_t WorkerLink::parameters_floats() const {
  return impl_->params.complete_version < 0 ? 0 : impl_->params.complete_floats;
}

void WorkerLink::attach_table(std::span<float> dest) {
  Impl& m = *impl_;
  COVAR_ASSERT(m.admitted, "attach_table() before join()");
  m.attach(m.table, dest);
}

ParamStatus WorkerLink::receive_table(uint64_t version, std::span<float> dest, Millis timeout) {
  Impl& m = *impl_;
  COVAR_ASSERT(m.admitted, "receive_table() before join()");
  m.attach(m.table, dest);
  return m.receive(m.table, static_cast<int64_t>(version), timeout);
}

int64_t WorkerLink::table_version() const {
  return impl_->table.complete_version;
}
size_t WorkerLink::table_floats() const {
  return impl_->table.complete_version < 0 ? 0 : impl_->table.complete_floats;
}

void WorkerLink::send_gradient(uint64_t step, uint32_t shard, uint64_t param_version, std::span<const float> grad,
                               const ShardLoss& loss) {
  send_gradient_chunks(step, shard, param_version, grad, loss, 0, chunk_count(grad.size()));
}

size_t WorkerLink::chunk_count(size_t floats) const {
  return detail::chunk_count_for(floats, impl_->s.chunk_floats);
}
size_t WorkerLink::chunk_floats() const {
  return impl_->s.chunk_floats;
}

void WorkerLink::send_gradient_chunks(uint64_t step, uint32_t shard, uint64_t param_version,
                                      std::span<const float> grad, const ShardLoss& loss, size_t chunk_begin,
                                      size_t chunk_end) {
  Impl& m = *impl_;
  const size_t n_chunks = chunk_count(grad.size());
  COVAR_ASSERT(chunk_begin <= chunk_end && chunk_end <= n_chunks, "chunks [{}, {}) of {}", chunk_begin, chunk_end,
               n_chunks);
  COVAR_ASSERT(m.admitted, "send_gradient() before join()");
  COVAR_ASSERT(grad.size() <= m.adm.param_count, "send_gradient: {} floats, capacity {}", grad.size(),
               m.adm.param_count);
  m.write_chunks(step, param_version, shard, grad, loss, chunk_begin, chunk_end, nullptr);
}

void WorkerLink::Impl::write_chunks(uint64_t step, uint64_t param_version, uint32_t key, std::span<const float> v,
                                    const ShardLoss& loss, size_t chunk_begin, size_t chunk_end,
                                    dds::Writer<covar_wire_GradChunk>* fold) {
  const size_t n_chunks = detail::chunk_count_for(v.size(), s.chunk_floats), cf = s.chunk_floats;
  for (size_t i = chunk_begin; i < chunk_end; ++i) {
    const size_t n = chunk_len(i, v.size(), cf);
    const float* p = v.data() + i * cf;
    write_grad_chunk(GradHeader{step, adm.worker_id, param_version, static_cast<uint32_t>(n_chunks), v.size(),
                                detail::checksum(p, n), loss},
                     key, static_cast<uint32_t>(i), p, n, s.cfg.run_id, fold);
  }
}

void WorkerLink::Impl::write_grad_chunk(const GradHeader& h, uint32_t shard, uint32_t chunk, const float* p, size_t n,
                                        std::string_view run_id, dds::Writer<covar_wire_GradChunk>* fold) {
  covar_wire_GradChunk g{};
  g.shard = shard;
  g.chunk = chunk;
  dds::set_str(g.run_id, run_id);
  // The body goes straight into the send buffer and is sealed there: one copy of the floats.
  COVAR_ASSERT(n <= detail::kMaxChunkFloats, "chunk of {} floats", n);
  uint8_t* body = send_buf.data() + crypto::kHeaderBytes;
  detail::Packer b(body);
  b.put(h.step).put(h.worker_id).put(h.param_version).put(h.chunk_count).put(h.total_floats);
  b.put(h.checksum);
  detail::write_loss(b, h.loss);
  b.bytes(p, n * sizeof(float));
  auto ad = crypto::Ad(fold != nullptr ? crypto::Topic::fold : crypto::Topic::grad).str(run_id).u32(shard).u32(chunk);
  const size_t len =
      (fold != nullptr ? fold_s : grad_s).seal_in_place(send_buf.data(), size_t(b.end() - body), ad.bytes());
  detail::set_sealed(g.sealed, send_buf.data(), len);
  if (fold) {
    fold->write(g);
    return;
  }
  last_grad_shard = shard;
  last_grad_chunk = chunk;
  last_grad_sealed = len;
  grad_w.write(g);
}

void WorkerLink::send_report(uint64_t step, uint32_t shard, uint64_t param_version, const ShardLoss& loss,
                             bool nonfinite) {
  Impl& m = *impl_;
  COVAR_ASSERT(m.admitted, "send_report() before join()");
  covar_wire_GradChunk g{};
  g.shard = shard;
  g.chunk = detail::kReportChunk;
  dds::set_str(g.run_id, m.s.cfg.run_id);
  std::vector<uint8_t> body, sealed;
  crypto::BodyWriter b(body);
  b.put(step).put(m.adm.worker_id).put(param_version);
  detail::write_loss(b, loss);
  b.put(uint8_t{nonfinite});
  m.grad_s.seal(body, crypto::Ad(crypto::Topic::grad).str(m.s.cfg.run_id).u32(shard).u32(g.chunk).bytes(), sealed);
  detail::set_sealed(g.sealed, sealed);
  m.grad_w.write(g);
}

bool WorkerLink::reach_next(const Assignment& a, Millis timeout) {
  Impl& m = *impl_;
  COVAR_ASSERT(a.chain && a.step == m.chain_step, "reach_next() without the chain assignment of step {}", a.step);
  if (a.next < 0) return true;  // the coordinator: matched since join()
  const auto deadline = Clock::now() + timeout;
  while (!m.fold_writer(uint32_t(a.next)).matches_participant(m.chain_next)) {
    if (Clock::now() >= deadline) {
      spdlog::warn("run {}: step {}: worker {} cannot be reached directly (its fold reader did not match within {} ms)",
                   m.s.cfg.run_id, a.step, a.next, timeout.count());
      m.report_unreachable(a);
      return false;
    }
    m.ws_fold.wait_until(deadline);
    clear_all(m);
  }
  return true;
}

void WorkerLink::Impl::report_unreachable(const Assignment& a) {
  covar_wire_GradChunk g{};
  g.shard = detail::kReducedShard;
  g.chunk = detail::kReportChunk;
  dds::set_str(g.run_id, s.cfg.run_id);
  std::vector<uint8_t> body, sealed;
  crypto::BodyWriter(body).put(a.step).put(adm.worker_id).put(a.param_version).put(static_cast<uint32_t>(a.next));
  grad_s.seal(body, crypto::Ad(crypto::Topic::grad).str(s.cfg.run_id).u32(g.shard).u32(g.chunk).bytes(), sealed);
  detail::set_sealed(g.sealed, sealed);
  grad_w.write(g);
}

std::span<float> WorkerLink::shared_sum_buffer() {
  Impl& m = *impl_;
  if (!m.out_seg) return {};
  m.out_seg.begin_write(0);  // until send_fold's notice
  return {m.out_seg.data(), m.out_seg.floats()};
}

void WorkerLink::send_fold(const Assignment& a, std::span<const float> sum, size_t chunk_begin, size_t chunk_end) {
  Impl& m = *impl_;
  COVAR_ASSERT(a.chain && a.step == m.chain_step, "send_fold() without the chain assignment of step {}", a.step);
  const size_t n_chunks = chunk_count(sum.size());
  COVAR_ASSERT(chunk_begin <= chunk_end && chunk_end <= n_chunks, "chunks [{}, {}) of {}", chunk_begin, chunk_end,
               n_chunks);
  // The next worker's reader was matched before the shards were computed (reach_next).
  const bool to_worker = a.next >= 0;
  if (a.next_shared && m.out_seg && sum.data() == m.out_seg.data()) {
    // The sum is where the next one maps it: once it is complete, a sealed notice of it goes,
    // with the segment's new stamp, instead of its chunks.
    if (chunk_end < n_chunks) return;
    const uint64_t stamp = m.out_seg.end_write(0);
    covar_wire_GradChunk g{};
    g.shard = to_worker ? static_cast<uint32_t>(a.next) : detail::kReducedShard;
    g.chunk = detail::kSharedChunk;
    dds::set_str(g.run_id, m.s.cfg.run_id);
    std::vector<uint8_t> body, sealed;
    crypto::BodyWriter b(body);
    b.put(a.step).put(m.adm.worker_id).put(a.param_version).put(static_cast<uint32_t>(n_chunks));
    b.put(uint64_t{sum.size()}).put(stamp);
    detail::write_loss(b, ShardLoss{});
    detail::write_ref(b, m.out_seg.ref());
    const auto ad =
        crypto::Ad(to_worker ? crypto::Topic::fold : crypto::Topic::grad).str(m.s.cfg.run_id).u32(g.shard).u32(g.chunk);
    (to_worker ? m.fold_s : m.grad_s).seal(body, ad.bytes(), sealed);
    detail::set_sealed(g.sealed, sealed);
    if (to_worker)
      m.fold_writer(uint32_t(a.next)).write(g);
    else
      m.grad_w.write(g);
    return;
  }
  m.write_chunks(a.step, a.param_version, to_worker ? static_cast<uint32_t>(a.next) : detail::kReducedShard, sum,
                 ShardLoss{}, chunk_begin, chunk_end, to_worker ? &m.fold_writer(uint32_t(a.next)) : nullptr);
}

int64_t WorkerLink::Impl::on_fold_chunk(covar_wire_GradChunk& g, const dds::Guid& from, const Assignment& a,
                                        std::span<float> dest) {
  if (dds::get_str(g.run_id) != s.cfg.run_id) {
    ++counters.foreign_run;
    return -1;
  }
  if (g.shard != adm.worker_id) return -1;  // another worker's (not opened)
  if (from.empty() || from != chain_prev) {
    ++counters.unknown_sender;
    return -1;
  }
  std::span<const uint8_t> plain;
  if (!detail::open_fresh(fold_o, detail::sealed_bytes(g.sealed),
                          crypto::Ad(crypto::Topic::fold).str(s.cfg.run_id).u32(g.shard).u32(g.chunk).bytes(), from,
                          (uint64_t{g.shard} << 32) | g.chunk, counters, s.cfg.run_id, plain))
    return -1;
  crypto::BodyReader r(plain);
  const detail::ChunkHeader h = detail::read_chunk_header(r);
  const auto [step_of, worker_id, param_version, chunk_count, total_floats, sum, unused_loss] =
      h;  // a fold's loss is zero: the reports carry the shards'
  const bool notice = g.chunk == detail::kSharedChunk;
  const detail::SegmentRef ref = notice ? detail::read_ref(r) : detail::SegmentRef{};
  const std::span<const uint8_t> payload = r.rest();
  if (!r.ok() || payload.size() % sizeof(float) != 0 || (notice && !payload.empty())) {
    ++counters.malformed;
    return -1;
  }
  if (step_of < a.step) {
    ++counters.stale;
    return -1;
  }
  if (step_of > a.step) {
    ++counters.future;
    return -1;
  }
  const size_t P = dest.size();
  if (int64_t{worker_id} != a.prev || param_version != a.param_version ||
      chunk_count != detail::chunk_count_for(P, s.chunk_floats) || total_floats != P) {
    ++counters.malformed;
    return -1;
  }
  if (notice) return on_fold_notice(h, ref, a, dest.size()) ? kWholeFold : -1;
  if (g.chunk >= chunk_count || payload.size() != chunk_len(g.chunk, P, s.chunk_floats) * sizeof(float)) {
    ++counters.malformed;
    return -1;
  }
  if (detail::checksum_bytes(payload.data(), payload.size()) != sum) {
    ++counters.bad_checksum;
    return -1;
  }
  if (fold_have[g.chunk]) {
    ++counters.duplicate;
    return -1;
  }
  fold_have[g.chunk] = 1;
  std::memcpy(dest.data() + size_t{g.chunk} * s.chunk_floats, payload.data(), payload.size());
  return g.chunk;
}

// The predecessor's whole sum, in its segment: mapped (once per predecessor); take_whole_fold checks
// the segment's stamp against the sealed one and copies the sum into dest chunk by chunk. A segment that does not map
// (the two workers cannot share memory after all) is reported like a worker that cannot be
// reached: the coordinator reduces.
bool WorkerLink::Impl::on_fold_notice(const detail::ChunkHeader& h, const detail::SegmentRef& ref, const Assignment& a,
                                      size_t floats) {
  if (ref.floats < floats || std::find(fold_have.begin(), fold_have.end(), 1) != fold_have.end()) {
    ++counters.malformed;  // too small, or some of the sum already came over DDS
    return false;
  }
  if (!prev_seg || prev_seg.ref() != ref) {
    std::string why;
    auto seg = detail::Segment::open(ref, &why);
    if (!seg) {
      spdlog::warn("run {}: step {}: worker {}'s shared memory does not map here ({})", s.cfg.run_id, a.step, a.prev,
                   why);
      Assignment us = a;
      us.next = a.prev;
      report_unreachable(us);
      return false;
    }
    prev_seg = std::move(*seg);
  }
  fold_in_expect = h.checksum;  // the stamp: checked by take_whole_fold before and after it reads
  std::fill(fold_have.begin(), fold_have.end(), 1);
  return true;
}

// After on_fold_notice: chunk by chunk, each read where it lies by the sink's take, between two
// looks at the predecessor's stamp (a seqlock's reader): the value its notice named before the
// first chunk and again before the last chunk is passed on, else the sum was not the one announced
// or changed while it was read, and is not passed on. That is reported like an unreachable
// predecessor: the coordinator then reduces.
bool WorkerLink::Impl::take_whole_fold(const Assignment& a, size_t floats, const WorkerLink::FoldSink& sink) {
  const size_t n = detail::chunk_count_for(floats, s.chunk_floats);
  const auto intact = [&] {
    if (prev_seg.holds(0, fold_in_expect)) return true;
    ++counters.bad_checksum;
    spdlog::error("run {}: step {}: worker {}'s sum is not the one its notice announced: the chain is given up",
                  s.cfg.run_id, a.step, a.prev);
    Assignment us = a;
    us.next = a.prev;
    report_unreachable(us);
    return false;
  };
  if (!intact()) return false;
  for (size_t c = 0; c < n; ++c) {
    sink.take(c, prev_seg.data() + c * s.chunk_floats);
    if (c + 1 == n && !intact()) return false;
    sink.pass_on(c);
  }
  return true;
}

FoldStatus WorkerLink::receive_fold(const Assignment& a, std::span<float> dest, const FoldSink& sink, Millis timeout) {
  Impl& m = *impl_;
  COVAR_ASSERT(a.chain && a.prev >= 0 && a.step == m.chain_step, "receive_fold() without a predecessor at step {}",
               a.step);
  const size_t n = chunk_count(dest.size());
  m.fold_have.assign(n, 0);
  size_t got = 0;
  const auto deadline = Clock::now() + timeout;
  dds_sample_info_t info;
  // What came while we were not waiting for it (drain_folds), oldest first.
  for (Impl::StashedFold& k : m.fold_stash) {
    covar_wire_GradChunk g{};
    g.shard = k.shard;
    g.chunk = k.chunk;
    dds::set_str(g.run_id, m.s.cfg.run_id);
    detail::set_sealed(g.sealed, k.sealed);
    const int64_t c = got < n ? m.on_fold_chunk(g, k.from, a, dest) : -1;
    if (c == Impl::kWholeFold) {
      if (!m.take_whole_fold(a, dest.size(), sink)) {
        m.fold_stash.clear();
        return FoldStatus::superseded;
      }
      got = n;
    } else if (c >= 0) {
      ++got;
      sink.take(size_t(c), dest.data() + size_t(c) * m.s.chunk_floats);
      sink.pass_on(size_t(c));
    } else if (got >= n) {  // the sum is complete: what else was kept is a repeat, or a stranger's
      ++(k.from == m.chain_prev ? m.counters.duplicate : m.counters.unknown_sender);
    }
  }
  m.fold_stash.clear();
  for (;;) {
    while (got < n && m.fold_r->take(m.fscratch.s, info)) {
      const int64_t c = m.on_fold_chunk(m.fscratch.s, m.fold_r->sender(info.publication_handle), a, dest);
      if (c == Impl::kWholeFold) {
        if (!m.take_whole_fold(a, dest.size(), sink)) return FoldStatus::superseded;
        got = n;
      } else if (c >= 0) {
        ++got;
        sink.take(size_t(c), dest.data() + size_t(c) * m.s.chunk_floats);
        sink.pass_on(size_t(c));
      }
    }
    if (got == n) return FoldStatus::complete;
    m.process_control_and_assignments();
    if (!m.pending.empty()) {
      return m.pending.front().kind == WorkerEvent::Kind::coordinator_gone ? FoldStatus::coordinator_gone
                                                                           : FoldStatus::superseded;
    }
    if (Clock::now() >= deadline) return FoldStatus::timeout;
    m.ws_fold.wait_until(deadline);
    clear_all(m);
  }
}

bool WorkerLink::coordinator_alive() const {
  return impl_->coord_alive;
}
uint32_t WorkerLink::worker_id() const {
  return impl_->adm.worker_id;
}
uint32_t WorkerLink::domain_id() const {
  return impl_->s.domain_id;
}
const Counters& WorkerLink::counters() const {
  return impl_->counters;
}

}  // namespace covar::comm
