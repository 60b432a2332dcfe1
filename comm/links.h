// The Impl structs behind CoordinatorLink and WorkerLink. INTERNAL to comm/ (and comm/inject.cpp).
#pragma once

#include <deque>
#include <map>
#include <optional>
#include <set>
#include <vector>

#include "comm/comm.h"
#include "comm/crypto.h"
#include "comm/session.h"
#include "comm/shm.h"

namespace covar::comm::detail {

// A sample of generated type T whose heap parts are owned here and freed once; the sealed
// sequence gets `cap` bytes up front (pre-faulted), which Cyclone fills in place on take.
template <class T>
struct Scratch {
  T s{};
  Scratch() = default;
  explicit Scratch(size_t cap) {
    s.sealed._buffer = static_cast<uint8_t*>(dds_alloc(cap));
    std::memset(s.sealed._buffer, 0, cap);
    s.sealed._maximum = static_cast<uint32_t>(cap);
    s.sealed._length = 0;
    s.sealed._release = true;
  }
  ~Scratch() { dds_sample_free(&s, dds::TopicTraits<T>::desc(), DDS_FREE_CONTENTS); }
  Scratch(const Scratch&) = delete;
  Scratch& operator=(const Scratch&) = delete;
};

inline constexpr size_t kMaxChunkFloats = 1u << 20;  // floats in the largest chunk (4 MiB)
// The IDL bound of the bulk `sealed` sequences: the largest chunk, its sealed header, the AEAD's
// overhead.
inline constexpr size_t kMaxSealedChunk = 4194560;
// The fields of a gradient chunk's sealed body before its floats (docs/protocol.md); a parameter
// chunk's are fewer.
inline constexpr size_t kGradHeaderBytes = 8 + 4 + 8 + 4 + 8 + 8 + 8 * 4 + 8 * 4 + 8;
static_assert(kMaxSealedChunk >= kMaxChunkFloats * 4 + kGradHeaderBytes + crypto::kOverhead);
// The sealed fields of a gradient or fold chunk before its floats (docs/protocol.md, "Topics").
struct ChunkHeader {
  uint64_t step = 0;
  uint32_t worker_id = 0;
  uint64_t param_version = 0;
  uint32_t chunk_count = 0;
  uint64_t total_floats = 0;
  uint64_t checksum = 0;  // of the floats; in a notice (kSharedChunk), the segment's stamp instead
  ShardLoss loss;
};
// A shard's loss as it travels (in a chunk's header and in a report): sums, counts, compute time.
inline ShardLoss read_loss(crypto::BodyReader& r) {
  ShardLoss l;
  for (double& x : l.sum) x = r.get<double>();
  for (double& x : l.count) x = r.get<double>();
  l.compute_seconds = r.get<double>();
  return l;
}
template <class Writer>  // crypto::BodyWriter or Packer
void write_loss(Writer& w, const ShardLoss& l) {
  for (double x : l.sum) w.put(x);
  for (double x : l.count) w.put(x);
  w.put(l.compute_seconds);
}
inline ChunkHeader read_chunk_header(crypto::BodyReader& r) {
  ChunkHeader h;
  h.step = r.get<uint64_t>();
  h.worker_id = r.get<uint32_t>();
  h.param_version = r.get<uint64_t>();
  h.chunk_count = r.get<uint32_t>();
  h.total_floats = r.get<uint64_t>();
  h.checksum = r.get<uint64_t>();
  h.loss = read_loss(r);
  return h;
}
// On covar_grad: the shard key of the chain's total, and the chunk key of a shard's report.
inline constexpr uint32_t kReducedShard = 0xFFFFFFFFu;
inline constexpr uint32_t kReportChunk = 0xFFFFFFFFu;
// On covar_params: chunk keys with this bit set carry the stage's constant table (the refine
// stage's coarse actions; CoordinatorLink::publish_table), the others the parameters.
inline constexpr uint32_t kTableKey = 0x80000000u;
// A chain assignment's tail after the shard list: prev, next (worker ids, -1: none / the
// coordinator), their participants, and whether our sum goes to the next (or the coordinator)
// through shared memory (kChainNextShared).
inline constexpr size_t kChainTailBytes = 8 + 8 + 16 + 16 + 1;
inline constexpr uint8_t kChainNextShared = 1;
// The same-host bulk path (docs/protocol.md, "Same-host bulk path"): on covar_params, the chunk key
// of a notice that a parameter version is in the coordinator's segment; on covar_grad and the fold
// topics, the chunk key of a notice that a sum is in the sender's segment.
inline constexpr uint32_t kSharedChunk = 0x40000000u;
template <class Writer>  // crypto::BodyWriter or Packer
void write_ref(Writer& w, const SegmentRef& r) {
  w.put(r.pid).put(r.fd).put(r.floats).bytes(r.tag.data(), r.tag.size());
}
inline SegmentRef read_ref(crypto::BodyReader& r) {
  SegmentRef ref;
  ref.pid = r.get<int64_t>();
  ref.fd = r.get<int32_t>();
  ref.floats = r.get<uint64_t>();
  for (uint8_t& b : ref.tag) b = r.get<uint8_t>();
  return ref;
}

// The sealed bytes of a sample, as a span the Opener decrypts in place.
template <class Seq>
std::span<uint8_t> sealed_bytes(Seq& q) {
  return {q._buffer, q._length};
}
// Points a sample's sealed sequence at `b` (serialised from there on write; not owned).
template <class Seq>
void set_sealed(Seq& q, uint8_t* p, size_t n) {
  q._buffer = p;
  q._length = q._maximum = static_cast<uint32_t>(n);
  q._release = false;
}
template <class Seq>
void set_sealed(Seq& q, std::vector<uint8_t>& b) {
  set_sealed(q, b.data(), b.size());
}
// Writes fixed-size fields and byte ranges into a pre-sized buffer (the bulk send path).
class Packer {
 public:
  explicit Packer(uint8_t* at) : p_(at) {}
  template <class T>
  Packer& put(const T& v) {
    std::memcpy(p_, &v, sizeof v);
    p_ += sizeof v;
    return *this;
  }
  Packer& bytes(const void* src, size_t n) {
    if (n) std::memcpy(p_, src, n);
    p_ += n;
    return *this;
  }
  uint8_t* end() const { return p_; }

 private:
  uint8_t* p_;
};

// Floats in chunk i of a vector of `total` floats.
inline size_t chunk_len(size_t i, size_t total, size_t cf) {
  size_t n = chunk_count_for(total, cf);
  return i + 1 < n ? cf : total - (n - 1) * cf;
}

void clear_status(dds_entity_t e);

// A vector assembled chunk by chunk, one version at a time, into the caller's buffer (a worker's
// parameters, and its stage table). A newer version restarts the assembly; dest then no longer
// holds the older one.
struct Assembly {
  float* dest = nullptr;
  size_t capacity = 0;            // floats of dest (0: nothing attached, every chunk is dropped)
  int64_t asm_version = -1;       // version being assembled, -1: none
  int64_t complete_version = -1;  // version complete in dest, -1: none
  std::vector<uint8_t> have;      // per chunk of a vector of `capacity` floats
  size_t received = 0;
  uint64_t asm_floats = 0;       // floats of the version being assembled
  uint64_t complete_floats = 0;  // floats of the complete version
  // Where the complete version is when it is not in dest: a slot of the coordinator's segment
  // (the same-host bulk path), left alone until two publications later.
  const float* view = nullptr;
  const float* complete_data() const { return view ? view : dest; }
  // A different buffer: nothing of it is known.
  void attach(float* d, size_t floats, size_t chunk_floats) {
    if (d == dest && floats == capacity) return;
    dest = d;
    capacity = floats;
    have.assign(chunk_count_for(floats, chunk_floats), 0);
    asm_version = complete_version = -1;
    view = nullptr;
    received = 0;
  }
  void detach() { attach(nullptr, 0, 1); }
  // Whether version v is news; false, counted, when it is the complete one (a duplicate: published
  // again for a late worker) or older than what is complete or being assembled (stale).
  bool is_new(int64_t v, Counters& c) const {
    if (v == complete_version) {
      ++c.duplicate;
      return false;
    }
    if (v < complete_version || v < asm_version) {
      ++c.stale;
      return false;
    }
    return true;
  }
  // Whether version `want` is complete (true), or superseded by a newer one being assembled or
  // complete (false); nullopt while it may still come.
  std::optional<bool> settled(int64_t want) const {
    if (complete_version == want) return true;
    if (complete_version > want || asm_version > want) return false;
    return std::nullopt;
  }
};

// Counts a dropped message that fails its seal or the replay rule, and logs the 1st, 10th,
// 100th, ... of each kind (a hostile peer must not fill the log).
void count_sealed_drop(uint64_t& counter, std::string_view run_id, const char* what);
// Opens a sealed message of one topic from `from` and applies the replay rule for its DDS
// instance; a message that fails either is counted (bad_seal, replayed) and false is returned.
// On success `plain` is the body.
bool open_fresh(crypto::Opener& o, std::span<uint8_t> sealed, std::span<const uint8_t> ad, const dds::Guid& from,
                uint64_t instance, Counters& counters, std::string_view run_id, std::span<const uint8_t>& plain);
// One line with every counter (logged when a link closes).
std::string describe(const Counters& c);

}  // namespace covar::comm::detail

namespace covar::comm {

struct CoordinatorLink::Impl {
  Impl(const CommConfig& cfg, const CoordinatorOptions& opt);

  enum class State { admitted, ready_pending, ready };
  struct WorkerRec {
    WorkerInfo info;
    uint64_t nonce = 0;
    dds::Guid guid;                      // its participant
    dds_instance_handle_t join_pub = 0;  // its Join writer: matched while the worker lives
    uint64_t challenge = 0;              // ours, in its JoinReply; its Ready must echo it
    State state = State::admitted;
    // The same-host bulk path: it mapped our parameter segment, and we mapped its own (where
    // its chain sums are); both, or it is sent everything over DDS.
    bool shared = false;
    detail::Segment out;
  };
  struct PendingReply {
    uint64_t nonce = 0;
    std::string refusal;         // non-empty: a refusal (clear, or sealed when `authenticated`)
    bool authenticated = false;  // the Join opened: seal the refusal, so the worker trusts it
    std::vector<uint8_t> body;   // admitted: the body to seal when it is written
    dds::Guid to;
    dds::Clock::time_point deadline;
  };
  struct ShardState {
    int64_t worker = -1;  // assigned worker at the current step, -1: none
    uint64_t version = 0;
    std::vector<uint8_t> have;
    size_t received = 0;
    bool complete = false;
    ShardLoss loss;
    void reset() {  // unassigned, nothing received
      worker = -1;
      version = 0;
      std::fill(have.begin(), have.end(), 0);
      received = 0;
      complete = false;
      loss = {};
    }
  };

  void process(dds::Clock::time_point now);
  // The handlers of received samples: `from` is the participant DDS says wrote it (empty: its
  // writer is gone). They touch no DDS entity, so fuzz/messages.cpp calls them directly.
  void on_join(const covar_wire_Join& j, const dds::Guid& from, dds_instance_handle_t join_pub,
               dds::Clock::time_point now);
  void on_ready(const covar_wire_Ready& r, const dds::Guid& from);
  void on_grad(const covar_wire_GradChunk& g, const dds::Guid& from);
  void on_report(uint32_t shard, const WorkerRec& w, crypto::BodyReader& r);
  void on_unreachable(const WorkerRec& w, crypto::BodyReader& r);
  void check_liveliness();
  void flush_replies(dds::Clock::time_point now);
  void check_ready();
  void write_param_chunk(std::string_view run_id, uint64_t version, uint32_t chunk, uint32_t count, uint64_t total,
                         const float* p, size_t n, uint64_t sum);
  // Chunks [first, last) (default: every one) of version `version` of v, under chunk keys
  // i | key_bits; returns the floats' bytes.
  uint64_t publish(uint64_t version, std::span<const float> v, uint32_t key_bits, size_t first = 0,
                   size_t last = SIZE_MAX);
  struct ChainTail {
    int64_t prev = -1, next = -1;
    dds::Guid prev_guid, next_guid;
    bool next_shared = false;  // the sum goes on through shared memory
  };
  // A notice that version `version` of the parameters is in slot `slot` of params_seg.
  void write_param_notice(uint64_t version, uint32_t slot, uint64_t floats, uint64_t stamp);
  // The chain's total in a worker's segment (a kSharedChunk notice on covar_grad).
  void on_shared_total(WorkerRec& w, const detail::ChunkHeader& h, const detail::SegmentRef& ref);
  void write_assignment(std::string_view run_id, uint32_t worker_id, uint64_t step, uint32_t stage,
                        uint64_t param_version, std::span<const uint32_t> shards, const ChainTail* chain = nullptr,
                        JobTag job = {});
  void write_control(std::string_view run_id, uint64_t seq, uint32_t kind, uint64_t step, std::string_view reason);
  // Writes; a write that fails (it cannot hand the sample to DDS within max_blocking_ms) says which
  // matched readers belong to no worker of the run. Writers are KEEP_LAST, so a reader that never
  // acknowledges does not hold one up (comm/session.h).
  template <class T>
  void write(dds::Writer<T>& w, const T& m, const char* topic);
  // authenticated: the Join opened (a holder of the secret with another build); the refusal is
  // sealed, so the worker can trust it and stop at once.
  void refuse(uint64_t nonce, const dds::Guid& to, const std::string& reason, dds::Clock::time_point now,
              bool authenticated = false);

  detail::Session s;
  CoordinatorOptions opt;
  crypto::RunKeys keys;
  size_t chunks;  // per vector of the full capacity (opt.param_count)
  dds::Reader<covar_wire_Join> join_r;
  dds::Writer<covar_wire_JoinReply> reply_w;
  dds::Reader<covar_wire_Ready> ready_r;
  dds::Writer<covar_wire_Assignment> assign_w;
  dds::Writer<covar_wire_ParamChunk> params_w;
  dds::Reader<covar_wire_GradChunk> grad_r;
  dds::Writer<covar_wire_Control> control_w;
  dds::WaitSet ws;
  crypto::Opener join_o, ready_o, grad_o;
  crypto::Sealer reply_s, assign_s, params_s, control_s;
  std::vector<uint8_t> send_buf;  // a sealed parameter chunk, allocated and pre-faulted once
  // The same-host bulk path (dds.shared_memory): two slots of opt.param_count floats, written in
  // turn, so that a worker still copying the last publication is not overwritten by this one.
  detail::Segment params_seg;
  uint32_t params_slot = 0;
  // The publication being staged (stage_parameters .. seal_staged / drop_staged).
  struct Staged {
    bool open = false;
    uint64_t version = 0;
    size_t floats = 0;
    int slot = -1;     // the same-host slot written, -1: none
    bool dds = false;  // chunks go over DDS too
    size_t chunks_sent = 0;
  } staged;
  std::vector<detail::Segment> retired;  // segments of workers gone during this step

  std::vector<float> grads;  // (S, P): shard s at [s*P, (s+1)*P); the chain's total in shard 0's place
  std::vector<ShardState> shards;
  // The current step's chain, when the workers reduce: reports arrive per shard (ShardState's
  // complete), the total from the chain's last worker (total.worker) into grads[0, P).
  bool chain = false;
  ShardState total;
  uint64_t step = 0;
  bool step_started = false;
  size_t step_floats = 0;  // gradient floats expected at this step (<= opt.param_count)
  size_t step_chunks = 0;
  std::map<uint32_t, WorkerRec> workers;
  std::map<uint64_t, uint32_t> by_nonce;
  std::set<uint64_t> refused_nonces;
  std::vector<PendingReply> replies;
  CoordinatorEvents events;
  Counters counters;
  Traffic traffic;
  uint64_t control_seq = 0;
  bool shutdown_sent = false;  // after it, a worker's exit is its answer, not a loss
  detail::Scratch<covar_wire_GradChunk> gscratch;
};

struct WorkerLink::Impl {
  Impl(const CommConfig& cfg, const WorkerOptions& opt);

  void process_control_and_assignments();
  void drain_params();  // into the attached buffers
  // Fold chunks that arrive while no chain waits for them are taken out of the reader (so it
  // never piles them up) and kept, at most 2 × chunks of them (the oldest are dropped as stale):
  // the predecessor's sum may come before this worker has seen its assignment. receive_fold()
  // handles them first.
  void drain_folds();
  struct StashedFold {
    dds::Guid from;
    uint32_t shard = 0, chunk = 0;
    std::vector<uint8_t> sealed;
  };
  std::deque<StashedFold> fold_stash;
  void attach(detail::Assembly& a, std::span<float> d);
  // Waits for version `version` of one assembly (parameters or table) as receive_parameters says.
  ParamStatus receive(detail::Assembly& a, int64_t version, Millis timeout);
  void check_coordinator();
  // The handlers of received samples: `from` is the participant DDS says wrote it (empty: its
  // writer is gone). They touch no DDS entity, so fuzz/messages.cpp calls them directly.
  // A parameter or table chunk (detail::kTableKey): whether it was used.
  bool on_param_chunk(covar_wire_ParamChunk& c, const dds::Guid& from);
  void on_control(covar_wire_Control& c, const dds::Guid& from);
  void on_assignment(covar_wire_Assignment& a, const dds::Guid& from);
  // A chunk of the predecessor's sum for assignment `a`: checked, copied into dest; its index,
  // kWholeFold for a notice of the whole sum in the predecessor's segment (copied into dest), or -1
  // when it was dropped.
  static constexpr int64_t kWholeFold = -2;
  int64_t on_fold_chunk(covar_wire_GradChunk& g, const dds::Guid& from, const Assignment& a, std::span<float> dest);
  // A JoinReply while joining: ignored (another worker's, forged, malformed), a clear refusal
  // (believed only if no admission follows), or the admission (coord, challenge, adm set). A
  // sealed refusal, or a coordinator with other chunk settings, fails (covar::Error).
  enum class Reply { ignored, clear_refusal, admitted };
  struct ReplyOutcome {
    Reply kind = Reply::ignored;
    std::string refusal;
  };
  ReplyOutcome on_reply(covar_wire_JoinReply& r, const dds::Guid& from);
  void write_join();
  using GradHeader = detail::ChunkHeader;  // the sealed fields of a gradient chunk before its floats
  void write_grad_chunk(const GradHeader& h, uint32_t shard, uint32_t chunk, const float* p, size_t n,
                        std::string_view run_id, dds::Writer<covar_wire_GradChunk>* fold = nullptr);
  // Chunks [chunk_begin, chunk_end) of vector v under DDS key `key`: a shard's gradient on
  // covar_grad (fold null), or a chain's sum on the next worker's fold topic / the total.
  void write_chunks(uint64_t step, uint64_t param_version, uint32_t key, std::span<const float> v,
                    const ShardLoss& loss, size_t chunk_begin, size_t chunk_end,
                    dds::Writer<covar_wire_GradChunk>* fold);
  // The participants of the chain neighbours of the assignment of `step` (on_assignment), and
  // whether our sum goes on through shared memory.
  uint64_t chain_step = 0;
  dds::Guid chain_prev, chain_next;
  bool chain_next_shared = false;
  std::vector<uint8_t> fold_have;
  // The same-host bulk path (docs/protocol.md): the coordinator's parameter segment as its
  // JoinReply offered it, mapped in join() when it can be; our own segment, for our chain sums;
  // the predecessor's, mapped when its first notice comes.
  detail::SegmentRef offered;
  detail::Segment coord_seg, out_seg, prev_seg;
  // A notice of the parameters in the coordinator's segment: whether it was used.
  bool on_param_notice(crypto::BodyReader& r);
  // A notice of the predecessor's sum in its segment, for assignment `a`: checked; then
  // take_whole_fold hands it to the sink a chunk at a time.
  bool on_fold_notice(const detail::ChunkHeader& h, const detail::SegmentRef& ref, const Assignment& a, size_t floats);
  bool take_whole_fold(const Assignment& a, size_t floats, const WorkerLink::FoldSink& sink);
  uint64_t fold_in_expect = 0;  // the stamp the predecessor's notice gave
  // Tells the coordinator that the next worker of assignment `a` cannot be reached (it then
  // reduces itself).
  void report_unreachable(const Assignment& a);

  detail::Session s;
  WorkerOptions opt;
  crypto::RunKeys keys;
  uint64_t nonce;
  dds::Writer<covar_wire_Join> join_w;
  dds::Reader<covar_wire_JoinReply> reply_r;
  dds::Writer<covar_wire_Ready> ready_w;
  dds::Reader<covar_wire_Assignment> assign_r;
  dds::Reader<covar_wire_ParamChunk> params_r;
  dds::Writer<covar_wire_GradChunk> grad_w;
  dds::Reader<covar_wire_Control> control_r;
  // A chain's sums, on the recipient's own topic (Session::fold_topic): a writer per next worker,
  // made when first needed, and our reader, made once our id is known (join()).
  struct FoldOut {
    dds::Entity topic;
    std::unique_ptr<dds::Writer<covar_wire_GradChunk>> w;
  };
  std::map<uint32_t, FoldOut> fold_out;
  dds::Writer<covar_wire_GradChunk>& fold_writer(uint32_t to);
  dds::Entity fold_in;
  std::unique_ptr<dds::Reader<covar_wire_GradChunk>> fold_r;
  // Separate waitsets, so that data one call does not take (parameters while waiting for an
  // assignment) cannot keep another call's wait triggered.
  dds::WaitSet ws_join;    // replies, and every endpoint's matched status
  dds::WaitSet ws_next;    // assignments, control, control reader status
  dds::WaitSet ws_params;  // parameter chunks, parameter reader status
  dds::WaitSet ws_fold;    // a chain's fold chunks, and what supersedes waiting for them
  crypto::Opener reply_o, assign_o, params_o, control_o, fold_o;
  crypto::Sealer join_s, ready_s, grad_s, fold_s;
  std::vector<uint8_t> send_buf;                      // a sealed gradient chunk, allocated and pre-faulted once
  uint64_t challenge = 0;                             // the coordinator's, from the JoinReply; echoed in Ready
  uint32_t last_grad_shard = 0, last_grad_chunk = 0;  // of send_buf (comm/inject.h replays it)
  size_t last_grad_sealed = 0;                        // its sealed length

  bool admitted = false;
  bool params_in_next = false;  // ws_next also wakes on parameter chunks (once a buffer is attached)
  Admission adm;
  dds::Guid coord;
  bool coord_alive = false;
  bool coord_gone_reported = false;
  std::deque<WorkerEvent> pending;
  uint64_t last_step = 0;
  bool any_step = false;
  uint64_t last_control_seq = 0;

  // The parameters and the stage table, assembled into the caller's buffers.
  detail::Assembly params, table;
  size_t chunks = 0;                               // of a full-capacity parameter vector
  detail::Scratch<covar_wire_GradChunk> fscratch;  // a fold chunk being taken
  detail::Scratch<covar_wire_ParamChunk> pscratch;
  Counters counters;
};

}  // namespace covar::comm
