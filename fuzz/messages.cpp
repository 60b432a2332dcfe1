// The coordinator's and the worker's message handlers (comm/links.h: on_join, on_ready, on_grad;
// on_reply, on_assignment, on_param_chunk, on_control, on_fold_chunk; the chain's reports and totals) on
// arbitrary samples of every topic.
//
// One CoordinatorLink and one WorkerLink live for the whole process, each with its DDS
// participant in a partition of its own (a run id of its own), so nothing reaches them but the
// samples this target hands to their handlers. Input byte 0 picks the end; every input starts
// from the same state: the coordinator has admitted and readied one worker W and assigned it
// every shard of step 1; the worker is either still joining or admitted by coordinator C with a
// parameter buffer and a stage-table buffer attached. Then up to 24 samples, each from one of four senders: the
// member (W to the coordinator, C to the worker) sealing with the run's keys, another member of
// the run (right keys, other participant), an outsider (another secret), or a writer already
// gone (empty participant). Each field of a sample is either the value that gets it past the
// checks or the fuzzer's; the sealed bytes are the sender's seal of a body made the same way,
// raw bytes, a seal with one byte changed, or the last seal of that topic again (a replay).
//
// A covar::Error is an accepted answer (a sealed refusal, another chunk size). Checked after
// each input: a shard is complete only with all its chunks, its gradient span inside the
// buffer; an assembled parameter or table version had every chunk and fits its buffer.
#include <fuzzer/FuzzedDataProvider.h>

#include <cstdlib>
#include <memory>
#include <string>
#include <vector>

#include <spdlog/spdlog.h>

#include "comm/links.h"
#include "fuzz.h"

namespace {

using namespace covar;
using namespace covar::comm;
using crypto::Topic;

constexpr size_t kChunkBytes = 64u << 10;  // the smallest dds.chunk_bytes
constexpr size_t kChunkFloats = kChunkBytes / 4;
constexpr size_t kParams = 2 * kChunkFloats + 100;  // three chunks, the last one short
constexpr size_t kTable = kChunkFloats + 50;        // the stage table: two chunks
constexpr uint32_t kShards = 3;
const std::string kSecret = "fuzz-secret-0123456789abcdef0123";

// One end's run: the coordinator's and the worker's are different runs, so that what the
// coordinator writes (assignments, replies) never queues up at the worker.
struct Run {
  std::string id;
  CommConfig cfg;
  crypto::RunKeys keys, wrong;
  explicit Run(const std::string& end) {
    id = "fuzz-" + end + "-" + std::to_string(::getpid()) + "-" + std::to_string(crypto::random_u64() % 100000);
    cfg.run_id = id;
    cfg.join_token = kSecret;
    cfg.chunk_bytes = kChunkBytes;
    cfg.tune_malloc = false;
    keys = crypto::derive_run_keys(id, kSecret);
    wrong = crypto::derive_run_keys(id, "not-the-secret");
  }
};

struct World {
  Run c{"c"}, w{"w"};
  std::unique_ptr<CoordinatorLink> coord;
  std::unique_ptr<WorkerLink> worker;
  std::vector<float> dest = std::vector<float>(kParams);
  std::vector<float> table = std::vector<float>(kTable);
  std::vector<float> fold_dest = std::vector<float>(kParams);
  // The same-host bulk path's memory: the worker's segment for the coordinator, the coordinator's
  // (and a chain predecessor's) for the worker. Filled with a pattern; notices give its stamps
  // (part 0: slot 0 and the sum; part 1: slot 1).
  detail::Segment seg;
  std::array<uint64_t, 2> stamps{};
  World() {
    spdlog::set_level(spdlog::level::off);  // a log line per admitted or dropped sample otherwise
    crypto::init();
    CoordinatorOptions co;
    co.param_count = kParams;
    co.shard_count = kShards;
    co.config_text = "[model]\n";
    co.build_fingerprint = "fuzz-build";
    coord = std::make_unique<CoordinatorLink>(c.cfg, co);
    WorkerOptions wo;
    wo.build_fingerprint = "fuzz-build";
    worker = std::make_unique<WorkerLink>(w.cfg, wo);
    seg = detail::Segment::create("covar-fuzz", 2 * detail::params_slot_stride(kParams));
    for (int i = 0; i < 2; ++i) seg.begin_write(i);
    for (size_t i = 0; i < seg.floats(); ++i) seg.data()[i] = float(i % 1000) * 0.125f;
    for (int i = 0; i < 2; ++i) stamps[size_t(i)] = seg.end_write(i);
  }
};

// A segment reference as a sample carries it: the real one, none, or the fuzzer's.
detail::SegmentRef pick_ref(FuzzedDataProvider& f, const detail::Segment& seg) {
  switch (f.ConsumeIntegralInRange(0, 2)) {
    case 0:
      return seg.ref();
    case 1:
      return {};
    default: {
      detail::SegmentRef r = seg.ref();
      r.pid = f.ConsumeIntegral<int64_t>();
      r.fd = f.ConsumeIntegral<int32_t>();
      r.floats = f.ConsumeIntegral<uint64_t>();
      r.tag[0] ^= f.ConsumeIntegral<uint8_t>();
      return r;
    }
  }
}

std::vector<uint8_t> bytes_of(const crypto::Ad& ad) {
  return {ad.bytes().begin(), ad.bytes().end()};
}

// How often an input reached the deepest states (COVAR_FUZZ_STATS=1 prints them at exit): a
// shard's gradient complete, a parameter version assembled, a JoinReply admitting, an
// assignment and a control message taken.
// Also the drop counters of both ends, summed over the inputs.
struct Reached {
  uint64_t shards = 0, versions = 0, tables = 0, admissions = 0, assignments = 0, controls = 0;
  Counters coordinator, worker;
  static void add(Counters& to, const Counters& c) {
    to.foreign_run += c.foreign_run, to.unknown_sender += c.unknown_sender, to.stale += c.stale;
    to.future += c.future, to.duplicate += c.duplicate, to.unassigned += c.unassigned;
    to.malformed += c.malformed, to.bad_checksum += c.bad_checksum, to.bad_seal += c.bad_seal;
    to.replayed += c.replayed;
  }
  ~Reached() {
    if (!std::getenv("COVAR_FUZZ_STATS")) return;
    std::fprintf(stderr,
                 "reached: shards %llu versions %llu tables %llu admissions %llu assignments %llu controls %llu\n",
                 (unsigned long long)shards, (unsigned long long)versions, (unsigned long long)tables,
                 (unsigned long long)admissions, (unsigned long long)assignments, (unsigned long long)controls);
    std::fprintf(stderr, "coordinator drops: %s\nworker drops: %s\n", detail::describe(coordinator).c_str(),
                 detail::describe(worker).c_str());
  }
} reached;

World& world() {
  static World w;
  return w;
}

dds::Guid guid_of(uint8_t tag) {
  dds::Guid g;
  g.v.fill(tag);
  return g;
}

// The four senders: 0 the member, 1 another member, 2 an outsider, 3 a writer already gone.
struct Sender {
  dds::Guid guid;
  const crypto::RunKeys* keys;
};

// Which fields of a sample are the fuzzer's: none, one (by index), or those of a 32-bit mask.
// The rest get the value that takes the sample past the checks, so one sample can reach the
// deepest state (a shard or a parameter version complete).
class Fields {
 public:
  explicit Fields(FuzzedDataProvider& f) : f_(f) {
    switch (f.ConsumeIntegralInRange(0, 2)) {
      case 0:
        fuzzed_ = 0;
        break;
      case 1:
        fuzzed_ = uint32_t{1} << f.ConsumeIntegralInRange(0, 31);
        break;
      default:
        fuzzed_ = f.ConsumeIntegral<uint32_t>();
    }
  }
  template <class T>
  T pick(T valid) {
    return next() ? f_.ConsumeIntegral<T>() : valid;
  }
  double pick_double(double valid) {
    if (!next()) return valid;
    const uint64_t bits = f_.ConsumeIntegral<uint64_t>();
    double d;
    std::memcpy(&d, &bits, 8);
    return d;
  }
  std::string pick_str(const std::string& valid, size_t max) {
    return next() ? f_.ConsumeRandomLengthString(max) : valid;
  }

 private:
  bool next() { return (fuzzed_ >> (bit_++ % 32)) & 1u; }
  FuzzedDataProvider& f_;
  uint32_t fuzzed_ = 0;
  unsigned bit_ = 0;
};

// The body of a notice that a sum (a fold's, or the chain's total) is in a segment: step 1, worker
// `from`, version 1, kParams floats in three chunks, the world segment's stamp and reference.
std::vector<uint8_t> sum_notice(FuzzedDataProvider& f, Fields& fl, uint32_t from, const World& wd) {
  std::vector<uint8_t> b;
  crypto::BodyWriter bw(b);
  bw.put(fl.pick<uint64_t>(1)).put(fl.pick<uint32_t>(from)).put(fl.pick<uint64_t>(1)).put(fl.pick<uint32_t>(3));
  bw.put(fl.pick<uint64_t>(kParams)).put(fl.pick<uint64_t>(wd.stamps[0]));
  for (int i = 0; i < 2 * int(ShardLoss::kSlots) + 1; ++i) bw.put(fl.pick_double(0.0));
  detail::write_ref(bw, pick_ref(f, wd.seg));
  return b;
}

// The sealed bytes of a sample: the sender's seal of `body`, raw bytes, a seal with a byte
// changed, or the last seal of this topic again.
struct SealState {
  std::map<std::pair<int, Topic>, std::unique_ptr<crypto::Sealer>> sealers;
  std::map<Topic, std::vector<uint8_t>> last;
};

std::vector<uint8_t> sealed_bytes(FuzzedDataProvider& f, SealState& st, const Sender& who, int who_i, Topic t,
                                  const std::vector<uint8_t>& body, const std::vector<uint8_t>& ad) {
  std::vector<uint8_t> out;
  switch (f.ConsumeIntegralInRange(0, 3)) {
    case 0:
    case 2: {
      auto& s = st.sealers[{who_i, t}];
      if (!s) s = std::make_unique<crypto::Sealer>((*who.keys)[t], who.guid);
      s->seal(body, ad, out);
      if (!out.empty() && f.remaining_bytes() > 0 && f.ConsumeBool())
        out[f.ConsumeIntegralInRange<size_t>(0, out.size() - 1)] ^= f.ConsumeIntegralInRange<uint8_t>(1, 255);
      break;
    }
    case 1:
      out = f.ConsumeBytes<uint8_t>(f.ConsumeIntegralInRange<size_t>(0, 256));
      break;
    case 3:
      out = st.last[t];
      break;
  }
  st.last[t] = out;
  return out;
}

// A payload of n floats: a pattern from one input byte (a bit pattern of any kind: NaN too).
std::vector<uint8_t> payload(FuzzedDataProvider& f, size_t n_floats) {
  std::vector<uint8_t> p(n_floats * 4, f.ConsumeIntegral<uint8_t>());
  return p;
}

// Valid samples for the prologues: chunk `chunk` of shard `shard`'s gradient (step 1, version
// 1) from worker `id`, and chunk `chunk` of parameter version 1.
void deliver_valid_grad(CoordinatorLink::Impl& m, const Run& w, crypto::Sealer& s, const dds::Guid& from, uint32_t id,
                        uint32_t shard, uint32_t chunk) {
  const std::vector<float> pl(detail::chunk_len(chunk, kParams, kChunkFloats), 0.25f);
  std::vector<uint8_t> b, sealed;
  crypto::BodyWriter bw(b);
  bw.put(uint64_t{1}).put(id).put(uint64_t{1}).put(uint32_t{3}).put(uint64_t{kParams});
  bw.put(detail::checksum(pl.data(), pl.size()));
  for (int i = 0; i < 2 * int(ShardLoss::kSlots) + 1; ++i) bw.put(0.5);
  bw.bytes(pl.data(), pl.size() * 4);
  s.seal(b, crypto::Ad(Topic::grad).str(w.id).u32(shard).u32(chunk).bytes(), sealed);
  covar_wire_GradChunk g{};
  g.shard = shard;
  g.chunk = chunk;
  dds::set_str(g.run_id, w.id);
  detail::set_sealed(g.sealed, sealed);
  m.on_grad(g, from);
}

// Chunk `chunk` of version 1 of the parameters (kParams floats) or, with of_table, of the stage
// table (kTable floats, under its key bit).
void deliver_valid_params(WorkerLink::Impl& m, const Run& w, crypto::Sealer& s, const dds::Guid& from, uint32_t chunk,
                          bool of_table = false) {
  const size_t floats = of_table ? kTable : kParams;
  const std::vector<float> pl(detail::chunk_len(chunk, floats, kChunkFloats), 0.5f);
  std::vector<uint8_t> b, sealed;
  crypto::BodyWriter bw(b);
  bw.put(uint64_t{1}).put(uint32_t(detail::chunk_count_for(floats, kChunkFloats))).put(uint64_t{floats});
  bw.put(detail::checksum(pl.data(), pl.size()));
  bw.bytes(pl.data(), pl.size() * 4);
  const uint32_t key = of_table ? chunk | detail::kTableKey : chunk;
  s.seal(b, crypto::Ad(Topic::params).str(w.id).u32(key).bytes(), sealed);
  covar_wire_ParamChunk c{};
  c.chunk = key;
  dds::set_str(c.run_id, w.id);
  detail::set_sealed(c.sealed, sealed);
  m.on_param_chunk(c, from);
}

void reset(CoordinatorLink::Impl& m) {
  m.workers.clear();
  m.by_nonce.clear();
  m.refused_nonces.clear();
  m.replies.clear();
  m.events = {};
  m.counters = {};
  m.traffic = {};
  m.join_o = crypto::Opener(m.keys[Topic::join]);
  m.ready_o = crypto::Opener(m.keys[Topic::ready]);
  m.grad_o = crypto::Opener(m.keys[Topic::grad]);
  m.step_started = false;
  m.step = 0;
}

void fuzz_coordinator(FuzzedDataProvider& f, bool two_chunks_in) {
  World& wd = world();
  const Run& w = wd.c;
  CoordinatorLink& link = *wd.coord;
  CoordinatorLink::Impl& m = link.impl();
  reset(m);
  const auto now = dds::Clock::now();
  const Sender senders[4] = {
      {guid_of(1), &w.keys}, {guid_of(2), &w.keys}, {guid_of(3), &w.wrong}, {dds::Guid{}, &w.keys}};
  const uint64_t nonce = 0x1234;
  SealState st;
  // W joins (sealed by the member) and is made ready: its participant cannot match ours here.
  auto join_body = [&](Fields& fl) {
    std::vector<uint8_t> b;
    crypto::BodyWriter(b)
        .str(fl.pick_str("host", 200))
        .put(fl.pick<int64_t>(42))
        .put(fl.pick<uint32_t>(1))
        .put(fl.pick<int32_t>(-1))
        .str(fl.pick_str("fuzz-build", 64));
    return b;
  };
  {
    covar_wire_Join j{};
    j.nonce = nonce;
    dds::set_str(j.run_id, w.id);
    j.protocol_version = kProtocolVersion;
    std::vector<uint8_t> b, sealed;
    crypto::BodyWriter(b).str("host").put(int64_t{42}).put(uint32_t{1}).put(int32_t{-1}).str("fuzz-build");
    auto& s = st.sealers[{0, Topic::join}];  // shared with the samples below: one session
    s = std::make_unique<crypto::Sealer>(w.keys[Topic::join], senders[0].guid);
    s->seal(b, crypto::Ad(Topic::join).str(w.id).u64(nonce).u32(kProtocolVersion).bytes(), sealed);
    detail::set_sealed(j.sealed, sealed);
    m.on_join(j, senders[0].guid, 7, now);
    if (m.workers.size() != 1) __builtin_trap();
    auto& rec = m.workers.begin()->second;
    rec.state = CoordinatorLink::Impl::State::ready;
    if (f.ConsumeBool()) {  // on this host: its sums come through its segment
      auto out = detail::Segment::open(wd.seg.ref(), nullptr);
      if (!out) __builtin_trap();
      rec.out = std::move(*out);
      rec.shared = true;
    }
  }
  const uint32_t id = m.workers.begin()->first;
  const uint64_t challenge = m.workers.begin()->second.challenge;
  link.begin_step(1, kParams);
  const uint32_t all[kShards] = {0, 1, 2};
  // Shard by shard, or a chain of one worker (reports and the total: train.reduce = "workers").
  const bool chain = f.ConsumeBool();
  if (chain) {
    const CoordinatorLink::ChainPart part{id, 0, kShards};
    if (!link.assign_chain(0, 1, std::span(&part, 1))) __builtin_trap();
  } else {
    link.assign(id, 0, 1, all);
  }
  if (two_chunks_in && !chain) {  // W has sent two of shard 0's three chunks: one more completes it
    auto& sealer = st.sealers[{0, Topic::grad}];
    sealer = std::make_unique<crypto::Sealer>(w.keys[Topic::grad], senders[0].guid);
    for (uint32_t c : {0u, 1u}) deliver_valid_grad(m, w, *sealer, senders[0].guid, id, 0, c);
    if (m.shards[0].received != 2) __builtin_trap();
  }

  for (int n = 0; n < 24 && f.remaining_bytes() > 0; ++n) {
    const int topic = f.ConsumeIntegralInRange(0, 2);
    const int who_i = f.ConsumeIntegralInRange(0, 3);
    const Sender& who = senders[who_i];
    Fields fl(f);
    if (topic == 0) {
      covar_wire_Join j{};
      j.nonce = fl.pick<uint64_t>(nonce);
      dds::set_str(j.run_id, fl.pick_str(w.id, 80));
      j.protocol_version = fl.pick<uint32_t>(kProtocolVersion);
      const auto sealed =
          sealed_bytes(f, st, who, who_i, Topic::join, join_body(fl),
                       bytes_of(crypto::Ad(Topic::join).str(w.id).u64(j.nonce).u32(j.protocol_version)));
      std::vector<uint8_t> buf = sealed;
      detail::set_sealed(j.sealed, buf);
      m.on_join(j, who.guid, 8 + uint64_t(who_i), now);
    } else if (topic == 1) {
      covar_wire_Ready r{};
      r.worker_id = fl.pick<uint32_t>(id);
      dds::set_str(r.run_id, fl.pick_str(w.id, 80));
      std::vector<uint8_t> b;
      crypto::BodyWriter rb(b);
      rb.put(fl.pick<uint64_t>(nonce)).put(fl.pick<uint64_t>(challenge)).put(fl.pick<uint8_t>(1));
      detail::write_ref(rb, pick_ref(f, wd.seg));
      const auto ad = crypto::Ad(Topic::ready).str(w.id).u32(r.worker_id);
      std::vector<uint8_t> buf = sealed_bytes(f, st, who, who_i, Topic::ready, b, bytes_of(ad));
      detail::set_sealed(r.sealed, buf);
      m.on_ready(r, who.guid);
    } else {
      covar_wire_GradChunk g{};
      g.shard = fl.pick<uint32_t>(f.ConsumeBool() ? detail::kReducedShard
                                                  : f.ConsumeIntegralInRange<uint32_t>(0, kShards - 1));
      g.chunk = fl.pick<uint32_t>(f.ConsumeBool()   ? detail::kReportChunk
                                  : f.ConsumeBool() ? detail::kSharedChunk
                                                    : f.ConsumeIntegralInRange<uint32_t>(0, 2));
      dds::set_str(g.run_id, fl.pick_str(w.id, 80));
      if (g.chunk == detail::kSharedChunk) {  // the chain's total is in the worker's segment
        const std::vector<uint8_t> b = sum_notice(f, fl, id, wd);
        const auto ad = crypto::Ad(Topic::grad).str(w.id).u32(g.shard).u32(g.chunk);
        std::vector<uint8_t> buf = sealed_bytes(f, st, who, who_i, Topic::grad, b, bytes_of(ad));
        detail::set_sealed(g.sealed, buf);
        m.on_grad(g, who.guid);
        continue;
      }
      if (g.chunk == detail::kReportChunk) {  // a shard's report, or (the total's key) "cannot reach the next"
        std::vector<uint8_t> b;
        crypto::BodyWriter bw(b);
        bw.put(fl.pick<uint64_t>(1)).put(fl.pick<uint32_t>(id)).put(fl.pick<uint64_t>(1));
        if (g.shard == detail::kReducedShard) {
          bw.put(fl.pick<uint32_t>(1));
        } else {
          for (int i = 0; i < 2 * int(ShardLoss::kSlots) + 1; ++i) bw.put(fl.pick_double(0.5));
          bw.put(fl.pick<uint8_t>(0));
        }
        const auto ad = crypto::Ad(Topic::grad).str(w.id).u32(g.shard).u32(g.chunk);
        std::vector<uint8_t> buf = sealed_bytes(f, st, who, who_i, Topic::grad, b, bytes_of(ad));
        detail::set_sealed(g.sealed, buf);
        m.on_grad(g, who.guid);
        continue;
      }
      const size_t len = detail::chunk_len(std::min<uint32_t>(g.chunk, 2), kParams, kChunkFloats);
      const auto pl =
          f.ConsumeBool() ? payload(f, len) : f.ConsumeBytes<uint8_t>(f.ConsumeIntegralInRange<size_t>(0, 64));
      std::vector<uint8_t> b;
      crypto::BodyWriter bw(b);
      bw.put(fl.pick<uint64_t>(1)).put(fl.pick<uint32_t>(id)).put(fl.pick<uint64_t>(1)).put(fl.pick<uint32_t>(3));
      bw.put(fl.pick<uint64_t>(kParams)).put(fl.pick<uint64_t>(detail::checksum_bytes(pl.data(), pl.size())));
      for (int i = 0; i < 2 * int(ShardLoss::kSlots) + 1; ++i) bw.put(fl.pick_double(0.5));
      bw.bytes(pl.data(), pl.size());
      const auto ad = crypto::Ad(Topic::grad).str(w.id).u32(g.shard).u32(g.chunk);
      std::vector<uint8_t> buf = sealed_bytes(f, st, who, who_i, Topic::grad, b, bytes_of(ad));
      detail::set_sealed(g.sealed, buf);
      m.on_grad(g, who.guid);
    }
    m.flush_replies(now);
  }
  // What the handlers accepted is consistent.
  reached.shards += m.events.shards.size();
  Reached::add(reached.coordinator, m.counters);
  if (!chain && (!m.events.reports.empty() || !m.events.reduced.empty() || !m.events.unreachable.empty()))
    __builtin_trap();                                       // chain messages outside a chain
  if (chain && !m.events.shards.empty()) __builtin_trap();  // a shard's gradient inside one
  if (m.events.reduced.size() > 1 || (!m.events.reduced.empty() && m.events.reduced[0].grad.size() != kParams))
    __builtin_trap();
  for (const ShardReport& r : m.events.reports)
    if (r.shard >= kShards || !m.shards[r.shard].complete) __builtin_trap();
  for (const ShardGradient& s : m.events.shards) {
    if (s.shard >= kShards || s.grad.size() != kParams) __builtin_trap();
    const auto& sh = m.shards[s.shard];
    if (!sh.complete || sh.received != m.step_chunks) __builtin_trap();
    if (s.grad.data() < m.grads.data() || s.grad.data() + s.grad.size() > m.grads.data() + m.grads.size())
      __builtin_trap();
  }
}

void reset(WorkerLink::Impl& m, bool admitted, const dds::Guid& coord) {
  m.reply_o = crypto::Opener(m.keys[Topic::reply]);
  m.assign_o = crypto::Opener(m.keys[Topic::assign]);
  m.params_o = crypto::Opener(m.keys[Topic::params]);
  m.control_o = crypto::Opener(m.keys[Topic::control]);
  m.counters = {};
  m.pending.clear();
  m.last_step = 0;
  m.any_step = false;
  m.last_control_seq = 0;
  m.admitted = admitted;
  m.coord = admitted ? coord : dds::Guid{};
  m.coord_alive = admitted;
  m.adm = Admission{};
  if (admitted) {
    m.adm.worker_id = 0;
    m.adm.param_count = kParams;
    m.adm.chunk_floats = kChunkFloats;
    m.chunks = detail::chunk_count_for(kParams, m.s.chunk_floats);
  }
  m.params.detach();
  m.table.detach();
  m.coord_seg = {};
  m.prev_seg = {};
}

void fuzz_worker(FuzzedDataProvider& f, bool admitted, bool two_chunks_in) {
  World& wd = world();
  const Run& w = wd.w;
  WorkerLink::Impl& m = wd.worker->impl();
  const Sender senders[4] = {
      {guid_of(9), &w.keys}, {guid_of(10), &w.keys}, {guid_of(11), &w.wrong}, {dds::Guid{}, &w.keys}};
  reset(m, admitted, senders[0].guid);
  if (admitted) m.attach(m.params, wd.dest), m.attach(m.table, wd.table);
  if (admitted && f.ConsumeBool()) {  // on the coordinator's host: parameters come through its segment
    auto seg = detail::Segment::open(wd.seg.ref(), nullptr);
    if (!seg) __builtin_trap();
    m.coord_seg = std::move(*seg);
  }
  // Our place in a chain at step 1: after worker 1 (sender 1), before the coordinator.
  comm::Assignment fold_a;
  fold_a.step = 1, fold_a.param_version = 1, fold_a.shards = {1}, fold_a.chain = true, fold_a.prev = 1;
  m.chain_step = 1;
  m.chain_prev = senders[1].guid;
  m.fold_o = crypto::Opener(m.keys[Topic::fold]);
  m.fold_have.assign(detail::chunk_count_for(kParams, kChunkFloats), 0);
  SealState st;
  if (admitted && two_chunks_in) {  // two of version 1's three chunks are in: one more completes it
    auto& sealer = st.sealers[{0, Topic::params}];
    sealer = std::make_unique<crypto::Sealer>(w.keys[Topic::params], senders[0].guid);
    for (uint32_t c : {0u, 1u}) deliver_valid_params(m, w, *sealer, senders[0].guid, c);
    deliver_valid_params(m, w, *sealer, senders[0].guid, 0, true);  // and one of the table's two
    if (m.params.received != 2 || m.table.received != 1) __builtin_trap();
  }
  for (int n = 0; n < 24 && f.remaining_bytes() > 0; ++n) {
    const int who_i = f.ConsumeIntegralInRange(0, 3);
    const Sender& who = senders[who_i];
    Fields fl(f);
    if (!admitted) {
      covar_wire_JoinReply r{};
      r.nonce = fl.pick<uint64_t>(m.nonce);
      dds::set_str(r.run_id, fl.pick_str(w.id, 80));
      r.protocol_version = fl.pick<uint32_t>(kProtocolVersion);
      const std::string why = f.ConsumeBool() ? std::string() : f.ConsumeRandomLengthString(300);
      dds::set_str(r.refusal, why);
      std::vector<uint8_t> b;
      crypto::BodyWriter(b)
          .put(fl.pick<uint32_t>(0))
          .put(fl.pick<uint64_t>(kParams))
          .put(fl.pick<uint32_t>(kChunkFloats))
          .put(fl.pick<uint64_t>(77))
          .str(fl.pick_str("{}", 40))
          .str(fl.pick_str("[model]\n", 40));
      {
        crypto::BodyWriter rb(b);
        detail::write_ref(rb, pick_ref(f, wd.seg));
      }
      const auto ad =
          crypto::Ad(Topic::reply).str(w.id).u64(r.nonce).u32(r.protocol_version).str(dds::get_str(r.refusal));
      std::vector<uint8_t> buf = sealed_bytes(f, st, who, who_i, Topic::reply, b, bytes_of(ad));
      r.sealed._buffer = buf.data();
      r.sealed._length = r.sealed._maximum = uint32_t(buf.size());
      r.sealed._release = false;
      const auto got = m.on_reply(r, who.guid);
      if (got.kind == WorkerLink::Impl::Reply::admitted) {
        ++reached.admissions;
        if (m.coord != who.guid || m.adm.chunk_floats != kChunkFloats) __builtin_trap();
        m.coord = dds::Guid{};  // joining again: the next reply may admit too
      }
      continue;
    }
    const int topic = f.ConsumeIntegralInRange(0, admitted ? 3 : 2);
    if (topic == 3) {  // a chunk of the previous chain worker's sum (sender 1 is that worker)
      covar_wire_GradChunk g{};
      g.shard = fl.pick<uint32_t>(0);
      g.chunk = fl.pick<uint32_t>(f.ConsumeBool() ? detail::kSharedChunk : f.ConsumeIntegralInRange<uint32_t>(0, 2));
      dds::set_str(g.run_id, fl.pick_str(w.id, 80));
      if (g.chunk == detail::kSharedChunk) {  // the whole sum, in the predecessor's segment
        const std::vector<uint8_t> b = sum_notice(f, fl, 1, wd);
        const auto ad = crypto::Ad(Topic::fold).str(w.id).u32(g.shard).u32(g.chunk);
        std::vector<uint8_t> buf = sealed_bytes(f, st, who, who_i, Topic::fold, b, bytes_of(ad));
        detail::set_sealed(g.sealed, buf);
        const int64_t c = m.on_fold_chunk(g, who.guid, fold_a, wd.fold_dest);
        if (c == WorkerLink::Impl::kWholeFold && who_i != 1) __builtin_trap();  // only the predecessor's
        continue;
      }
      const size_t len = detail::chunk_len(std::min<uint32_t>(g.chunk, 2), kParams, kChunkFloats);
      const auto pl =
          f.ConsumeBool() ? payload(f, len) : f.ConsumeBytes<uint8_t>(f.ConsumeIntegralInRange<size_t>(0, 64));
      std::vector<uint8_t> b;
      crypto::BodyWriter bw(b);
      bw.put(fl.pick<uint64_t>(1)).put(fl.pick<uint32_t>(1)).put(fl.pick<uint64_t>(1)).put(fl.pick<uint32_t>(3));
      bw.put(fl.pick<uint64_t>(kParams)).put(fl.pick<uint64_t>(detail::checksum_bytes(pl.data(), pl.size())));
      for (int i = 0; i < 2 * int(ShardLoss::kSlots) + 1; ++i) bw.put(fl.pick_double(0.5));
      bw.bytes(pl.data(), pl.size());
      const auto ad = crypto::Ad(Topic::fold).str(w.id).u32(g.shard).u32(g.chunk);
      std::vector<uint8_t> buf = sealed_bytes(f, st, who, who_i, Topic::fold, b, bytes_of(ad));
      detail::set_sealed(g.sealed, buf);
      const int64_t c = m.on_fold_chunk(g, who.guid, fold_a, wd.fold_dest);
      if (c >= 0 && (c > 2 || who_i != 1 || !m.fold_have[size_t(c)])) __builtin_trap();
      continue;
    }
    if (topic == 0) {
      covar_wire_Assignment a{};
      a.worker_id = fl.pick<uint32_t>(0);
      dds::set_str(a.run_id, fl.pick_str(w.id, 80));
      const uint32_t k = f.ConsumeIntegralInRange<uint32_t>(0, 8);
      std::vector<uint8_t> b;
      crypto::BodyWriter bw(b);
      bw.put(fl.pick<uint64_t>(1)).put(fl.pick<uint32_t>(0)).put(fl.pick<uint64_t>(1));
      bw.put(fl.pick<uint32_t>(0)).put(fl.pick<uint64_t>(1)).put(fl.pick<uint64_t>(0));  // job, job step, table
      bw.put(fl.pick<uint32_t>(k));
      const uint32_t first_shard = f.ConsumeIntegral<uint32_t>();
      const bool contiguous = f.ConsumeBool();
      for (uint32_t i = 0; i < k; ++i) bw.put(contiguous ? first_shard + i : f.ConsumeIntegral<uint32_t>());
      if (f.ConsumeBool()) {  // a chain's neighbours (prev, next, their participants)
        bw.put(fl.pick<int64_t>(-1)).put(fl.pick<int64_t>(1));
        const dds::Guid pg = f.ConsumeBool() ? dds::Guid{} : guid_of(12),
                        ng = f.ConsumeBool() ? dds::Guid{} : guid_of(13);
        bw.bytes(pg.v.data(), 16).bytes(ng.v.data(), 16);
        bw.put(fl.pick<uint8_t>(0));  // kChainNextShared, or not
      }
      const auto ad = crypto::Ad(Topic::assign).str(w.id).u32(a.worker_id);
      std::vector<uint8_t> buf = sealed_bytes(f, st, who, who_i, Topic::assign, b, bytes_of(ad));
      detail::set_sealed(a.sealed, buf);
      m.on_assignment(a, who.guid);
    } else if (topic == 1) {
      if (f.ConsumeBool()) {  // a notice: version v is in slot s of the coordinator's segment
        covar_wire_ParamChunk c{};
        c.chunk = fl.pick<uint32_t>(detail::kSharedChunk);
        dds::set_str(c.run_id, fl.pick_str(w.id, 80));
        std::vector<uint8_t> b;
        crypto::BodyWriter bw(b);
        const uint32_t slot = f.ConsumeIntegralInRange<uint32_t>(0, 1);
        bw.put(fl.pick<uint64_t>(f.ConsumeIntegralInRange<uint64_t>(1, 3))).put(fl.pick<uint32_t>(slot));
        bw.put(fl.pick<uint64_t>(kParams)).put(fl.pick<uint64_t>(wd.stamps[slot]));
        const auto ad = crypto::Ad(Topic::params).str(w.id).u32(c.chunk);
        std::vector<uint8_t> buf = sealed_bytes(f, st, who, who_i, Topic::params, b, bytes_of(ad));
        detail::set_sealed(c.sealed, buf);
        m.on_param_chunk(c, who.guid);
        continue;
      }
      covar_wire_ParamChunk c{};  // of the parameters (three chunks) or the stage table (two)
      const bool of_table = f.ConsumeBool();
      const size_t floats = of_table ? kTable : kParams;
      const uint32_t index = f.ConsumeIntegralInRange<uint32_t>(0, of_table ? 1 : 2);
      c.chunk = fl.pick<uint32_t>(of_table ? index | detail::kTableKey : index);
      dds::set_str(c.run_id, fl.pick_str(w.id, 80));
      const size_t len = detail::chunk_len(index, floats, kChunkFloats);
      const auto pl =
          f.ConsumeBool() ? payload(f, len) : f.ConsumeBytes<uint8_t>(f.ConsumeIntegralInRange<size_t>(0, 64));
      std::vector<uint8_t> b;
      crypto::BodyWriter bw(b);
      bw.put(fl.pick<uint64_t>(f.ConsumeIntegralInRange<uint64_t>(1, 3))).put(fl.pick<uint32_t>(of_table ? 2 : 3));
      bw.put(fl.pick<uint64_t>(floats)).put(fl.pick<uint64_t>(detail::checksum_bytes(pl.data(), pl.size())));
      bw.bytes(pl.data(), pl.size());
      const auto ad = crypto::Ad(Topic::params).str(w.id).u32(c.chunk);
      std::vector<uint8_t> buf = sealed_bytes(f, st, who, who_i, Topic::params, b, bytes_of(ad));
      detail::set_sealed(c.sealed, buf);
      m.on_param_chunk(c, who.guid);
    } else {
      covar_wire_Control c{};
      dds::set_str(c.run_id, fl.pick_str(w.id, 80));
      std::vector<uint8_t> b;
      crypto::BodyWriter(b)
          .put(fl.pick<uint64_t>(uint64_t(n) + 1))
          .put(fl.pick<uint32_t>(0))
          .put(fl.pick<uint64_t>(1))
          .str(fl.pick_str("", 300));
      const auto ad = crypto::Ad(Topic::control).str(w.id);
      std::vector<uint8_t> buf = sealed_bytes(f, st, who, who_i, Topic::control, b, bytes_of(ad));
      detail::set_sealed(c.sealed, buf);
      m.on_control(c, who.guid);
    }
  }
  Reached::add(reached.worker, m.counters);
  if (admitted) {
    for (const detail::Assembly* a : {&m.params, &m.table}) {
      size_t have = 0;
      for (uint8_t h : a->have) have += h;
      if (have != a->received) __builtin_trap();
      if (a->complete_version >= 0 && a->complete_floats > a->capacity) __builtin_trap();
      if (a->view && (a != &m.params || !m.coord_seg || a->view < m.coord_seg.data() ||
                      a->view + a->complete_floats > m.coord_seg.data() + m.coord_seg.floats()))
        __builtin_trap();  // a version "in the segment" lies inside it
    }
    reached.versions += m.params.complete_version >= 0;
    reached.tables += m.table.complete_version >= 0;
    for (const WorkerEvent& e : m.pending)
      ++(e.kind == WorkerEvent::Kind::assignment ? reached.assignments : reached.controls);
  }
  m.params.detach();
  m.table.detach();
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  FuzzedDataProvider f(data, size);
  const uint8_t mode = f.ConsumeIntegral<uint8_t>();
  covar::fuzz::expect_covar_error_or_success([&] {
    const bool two_chunks_in = (mode / 3) % 2 == 1;
    if (mode % 3 == 0)
      fuzz_coordinator(f, two_chunks_in);
    else
      fuzz_worker(f, mode % 3 == 2, two_chunks_in);
  });
  return 0;
}
