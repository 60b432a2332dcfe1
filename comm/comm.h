// covar's transport: the coordinator and worker ends of the DDS protocol (docs/protocol.md).
// No DDS type appears here; comm/dds.h (internal) wraps the Cyclone C API.
//
// Threading: a CoordinatorLink or WorkerLink is used from one thread at a time (it is not
// thread-safe; Cyclone's own threads do the network I/O). It may be handed from one thread to
// another with proper synchronisation: the worker process sends gradients from a sender thread
// while its main thread computes, and uses the link itself only once the sender is idle. Calls that
// wait take a timeout and block on a DDS waitset, never sleep. Sending calls do not wait for
// acknowledgements (KEEP_LAST writers, comm/session.h); a write DDS cannot take within
// CommConfig::max_blocking_ms throws.
//
// Everything is sealed (encrypted and authenticated, comm/crypto.h) with keys derived from the run
// secret; everything received is opened and checked (run id, sender, seal, replay, step/version,
// shard, chunk index and count, sizes, checksum); what fails is dropped and counted in counters().
#pragma once

#include <array>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <functional>
#include <memory>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "core/loss.h"

namespace covar {
class ConfigNode;
}

namespace covar::comm {

inline constexpr uint32_t kProtocolVersion = 9;  // docs/protocol.md, "Versioning"

using Millis = std::chrono::milliseconds;

struct CommConfig {
  std::string run_id;                    // [A-Za-z0-9_.-], 1..48 chars; names the partition, selects the domain
  std::string join_token;                // the run secret: never sent; every message is sealed with keys derived
                                         // from it and the run id, and a worker proves it to join (comm/crypto.h)
  std::string dds_config;                // Cyclone XML file; empty: the built-in copy of configs/dds/loopback.xml
  int lease_ms = 0;                      // participant lease (failure detection); 0: as the XML says (1 s)
  size_t chunk_bytes = size_t{1} << 20;  // bulk chunk size, 64 KiB..4 MiB, a multiple of 4
  int max_blocking_ms = 10000;           // longest a write may block on a full reliable history
  int domain_id = -1;                    // -1: derived from run_id (domain_for_run)
  bool tune_malloc = true;               // process-wide mallopt so freed DDS buffers are reused, not re-faulted
  // Workers on the coordinator's host (and user) take the parameters and pass gradient sums
  // through shared memory, with only sealed notices over DDS (docs/protocol.md, "Same-host bulk
  // path"). false: every byte over DDS, as to another host.
  bool shared_memory = true;
  // Across hosts (docs/multihost.md; comm/netplan.h makes the XML). Both empty: loopback.
  std::string listen;                   // coordinator: dds.listen, the interface (name or IPv4 address) to use
  std::string coordinator;              // worker: the coordinator's address (the join file's); the interface
                                        // is the one this host routes to it by
  std::vector<std::string> interfaces;  // dds.interfaces: what a dds.config XML may send on besides lo
  // dds.peers: the other hosts of the run (IPv4), added to the discovery peers of the XML made for
  // `listen` / `coordinator`, so that workers on different hosts find each other (the workers'
  // reduction passes sums from worker to worker). The join file carries them to the workers.
  std::vector<std::string> peers;
};
// Reads the [dds] table: config, lease_ms, chunk_bytes, max_blocking_ms, domain_id, tune_malloc,
// shared_memory, listen, interfaces, peers.
void read_config(const ConfigNode& n, CommConfig& c);

// Fails (covar::Error) with a one-line reason when run_id is not usable.
void validate_run_id(std::string_view run_id);
// The DDS domain of a run: 1 + FNV-1a(run_id) mod 100, so ports stay below the ephemeral range.
uint32_t domain_for_run(std::string_view run_id);
// The partition every topic of a run lives in: "covar.<run_id>".
std::string partition_for_run(std::string_view run_id);
// 32 hex digits from /dev/urandom.
std::string make_join_token();
// The XML a CommConfig resolves to: dds.config (checked: comm/netplan.h), else one made for
// `listen` or `coordinator` when they are not loopback, else the built-in loopback.xml; with the
// lease substituted. Fails with one line naming the file or the interface.
std::string resolve_dds_xml(const CommConfig& c);
// Where the traffic of that config goes, for messages: "loopback", "veth1 10.77.0.2 (MTU 1500)
// towards 10.77.0.1", "dds.config FILE".
std::string describe_network(const CommConfig& c);

using covar::ShardLoss;  // core/loss.h: what a shard reports, model to trainer

// What was dropped on receipt, by reason. A message counts once, under its first failed check.
struct Counters {
  uint64_t foreign_run = 0;     // run id is not ours
  uint64_t unknown_sender = 0;  // not from an admitted worker (or not from its participant) /
                                // not from our coordinator
  uint64_t stale = 0;           // older step or parameter version than the current one
  uint64_t future = 0;          // newer step than the one being collected
  uint64_t duplicate = 0;       // a chunk or a shard already received
  uint64_t unassigned = 0;      // a shard this worker was not assigned at this step
  uint64_t malformed = 0;       // index out of range, wrong size, inconsistent header
  uint64_t bad_checksum = 0;    // payload does not match its checksum
  uint64_t bad_seal = 0;        // does not open: sealed under another secret, forged, tampered
                                // with, or written again by a participant that did not seal it
  uint64_t replayed = 0;        // opens, but its sequence number is not above the last one seen
                                // from that sender on that DDS instance
  uint64_t joins_refused = 0;   // a Join that does not open (wrong secret) or another version
  uint64_t total() const {
    return foreign_run + unknown_sender + stale + future + duplicate + unassigned + malformed + bad_checksum +
           bad_seal + replayed;
  }
};

// Bulk traffic through a coordinator's link, counted as the floats' bytes (the sealed headers and
// DDS framing add ~100 bytes per chunk): what parameter publications wrote (once per write, whatever
// the number of readers) and what accepted gradient chunks carried.
struct Traffic {
  uint64_t param_bytes_out = 0;
  uint64_t table_bytes_out = 0;  // publish_table()
  uint64_t grad_bytes_in = 0;
  // Of the above, what went through shared memory (the same-host bulk path) instead of DDS.
  uint64_t shared_bytes = 0;
};

enum class ControlKind : uint32_t { stop, shutdown, checkpoint };

struct WorkerInfo {
  uint32_t worker_id = 0;
  std::string host;
  int64_t pid = 0;
  uint32_t threads = 0;
};

// A complete, verified shard gradient. grad points into the link's buffers and stays valid until
// the next begin_step().
struct ShardGradient {
  uint64_t step = 0;
  uint32_t shard = 0;
  uint32_t worker_id = 0;
  uint64_t param_version = 0;
  std::span<const float> grad;
  ShardLoss loss;
};

// What a worker says of one shard when the workers reduce (train.reduce = "workers"): its loss,
// its compute time and whether its gradient held a NaN or Inf; the gradient itself only goes into
// the chain's sum.
struct ShardReport {
  uint64_t step = 0;
  uint32_t shard = 0;
  uint32_t worker_id = 0;
  uint64_t param_version = 0;
  ShardLoss loss;
  bool nonfinite = false;
};

// The chain's total: the sum of every shard's gradient in shard order, from the last worker of the
// chain. grad points into the link's buffers and stays valid until the next begin_step().
struct ReducedGradient {
  uint64_t step = 0;
  uint32_t worker_id = 0;
  uint64_t param_version = 0;
  std::span<const float> grad;
};

// A worker admitted although its build fingerprint differs (CoordinatorOptions::accept_build_mismatch).
struct BuildMismatch {
  WorkerInfo worker;
  std::string difference;  // core/fingerprint.h's line, ours first
};

struct CoordinatorEvents {
  std::vector<WorkerInfo> ready;          // workers that completed the ready handshake
  std::vector<uint32_t> gone;             // workers lost (liveliness or clean exit)
  std::vector<ShardGradient> shards;      // shards completed for the current step
  std::vector<BuildMismatch> mismatched;  // admitted with another build (once per worker)
  std::vector<ShardReport> reports;       // shard reports of the current step's chain
  std::vector<ReducedGradient> reduced;   // the chain's total (at most one per step)
  // Workers of the chain that cannot reach the next one (DDS discovery does not connect them:
  // workers on other hosts that only know the coordinator's address): the chain cannot work.
  std::vector<uint32_t> unreachable;
  bool empty() const {
    return ready.empty() && gone.empty() && shards.empty() && mismatched.empty() && reports.empty() &&
           reduced.empty() && unreachable.empty();
  }
};

struct CoordinatorOptions {
  size_t param_count = 0;    // capacity: floats of the largest parameter or gradient vector of the
                             // run (stages may differ; each step says its size, see begin_step)
  uint32_t shard_count = 0;  // micro-shards per step (S)
  std::string config_text;   // sent to every admitted worker (JoinReply.config_text)
  std::string data_spec;     // sent with it: how a worker finds and verifies the dataset (worker/)
  // core/fingerprint.h: a Join whose build differs is refused (sealed: the worker trusts the
  // reason), unless accept_build_mismatch, which admits it and reports it in the events.
  std::string build_fingerprint;
  bool accept_build_mismatch = false;
};

// What an assignment's work is (Assignment::job and job_step), carried to the worker as it is.
struct JobTag {
  uint32_t job = 0;
  uint64_t step = 0;
  uint64_t table_version = 0;  // the stage table the work needs (publish_table), 0: none
};

// The coordinator's end. Owns its DDS participant; gradient buffers (S × param_count floats)
// are allocated and pre-faulted once, here.
class CoordinatorLink {
 public:
  CoordinatorLink(const CommConfig& cfg, const CoordinatorOptions& opt);
  ~CoordinatorLink();
  CoordinatorLink(const CoordinatorLink&) = delete;
  CoordinatorLink& operator=(const CoordinatorLink&) = delete;

  // Processes joins, ready handshakes, liveliness and gradients until at least `min_workers`
  // workers are ready or the timeout passes; returns the ready workers. Events are kept for the
  // next poll().
  std::vector<WorkerInfo> wait_for_workers(size_t min_workers, Millis timeout);
  // Ready, live workers by id.
  std::vector<WorkerInfo> workers() const;

  // Sends parameter version `version` (params.size() <= param_count floats) to every worker
  // (chunked; blocks until handed to DDS). Publishing a version again is allowed (to bring a
  // late worker up to date).
  void publish_parameters(uint64_t version, std::span<const float> params);
  // The same publication made while its values are still being written (the optimizer's update,
  // issue 18 item 5): stage_parameters() returns where to write version `version` (`floats` <=
  // param_count): a slot of the same-host segment when workers on this host are ready, else empty
  // (the caller writes into a buffer of its own). send_staged(v, end) sends the DDS chunks that lie
  // wholly in [0, end) and were not sent yet, from v (the staged slot or the caller's buffer);
  // end = floats sends the rest. Then seal_staged() announces the version (the same-host notice),
  // or drop_staged() forgets it: a version dropped is never assigned, and never published again
  // (its chunks may have reached workers: the next publication takes a newer version).
  std::span<float> stage_parameters(uint64_t version, size_t floats);
  void send_staged(std::span<const float> v, size_t end);
  // Floats worth writing between two send_staged() calls: a chunk when chunks go over DDS, else
  // the whole version (nothing is sent before the seal).
  size_t staged_band() const;
  void seal_staged();
  void drop_staged();
  // Sends version `version` of the stage table (constant for a stage: the refine stage's coarse
  // actions) to every worker, on the parameters' topic under keys of their own, so that a
  // parameter publication never replaces it. An assignment names the table version it needs
  // (assign's `table_version`); publish it again when a worker joins late.
  void publish_table(uint64_t version, std::span<const float> table);

  // Starts collecting gradients for `step` (> every earlier step), each of `grad_floats` floats
  // (0: param_count; at most param_count): forgets earlier partial and complete shards and all
  // assignments. Spans from earlier polls become invalid.
  void begin_step(uint64_t step, size_t grad_floats = 0);
  // Assigns shards of the current step to a ready worker; only that worker's gradients for
  // those shards are accepted. Assigning a shard again (to another worker, after one was lost)
  // replaces the earlier assignment and discards its partial chunks (a complete shard stays).
  // Returns false (and sends nothing) when the worker is not, or no longer, ready.
  bool assign(uint32_t worker_id, uint32_t stage, uint64_t param_version, std::span<const uint32_t> shards,
              JobTag job = {});
  // The workers reduce (docs/protocol.md, "Reduction among the workers"): `chain` lists workers
  // and their contiguous shard ranges in shard order, ranges[i] = [first, end), covering
  // [0, shard_count). Each worker gets its range and its neighbours: it adds its shards to the sum
  // of the shards before them, which its predecessor sends it, and passes the result on; the last
  // one sends the total here (events.reduced), every worker a report per shard (events.reports).
  // Returns false (and sends nothing) when a worker of the chain is not, or no longer, ready.
  struct ChainPart {
    uint32_t worker_id = 0;
    uint32_t first = 0, end = 0;
  };
  bool assign_chain(uint32_t stage, uint64_t param_version, std::span<const ChainPart> chain, JobTag job = {});
  // Gives up the current step's chain (a worker of it was lost or stalled): its reports and
  // partial total are forgotten, and the step's shards are collected one by one again, through
  // assign().
  void abandon_chain();

  // Waits up to timeout for something to happen, handles everything that arrived, returns the
  // events (possibly empty on timeout). Returns as soon as there is at least one event.
  CoordinatorEvents poll(Millis timeout);

  // Control to every worker of the run.
  void send_control(ControlKind kind, uint64_t step, std::string_view reason = {});

  const Counters& counters() const;
  const Traffic& traffic() const;
  uint32_t domain_id() const;
  size_t chunk_floats() const;

  struct Impl;
  Impl& impl() { return *impl_; }  // for comm/inject.h (tests)

 private:
  std::unique_ptr<Impl> impl_;
};

struct WorkerOptions {
  uint32_t threads = 1;
  int32_t requested_id = -1;      // preferred id (covar train --workers N); taken: the lowest free one
  std::string build_fingerprint;  // sent in Join (core/fingerprint.h)
};

struct Admission {
  uint32_t worker_id = 0;
  size_t param_count = 0;  // capacity: the largest vector of the run (CoordinatorOptions::param_count)
  size_t chunk_floats = 0;
  std::string config_text;
  std::string data_spec;  // CoordinatorOptions::data_spec
};

struct Assignment {
  uint64_t step = 0;
  uint32_t stage = 0;
  uint64_t param_version = 0;
  // What the work is, for the trainer (opaque to the link, as stage is): its job kind and the
  // global step it belongs to (trainer: JobKind; a step's coarse-action sampling or its training).
  uint32_t job = 0;
  uint64_t job_step = 0;
  uint64_t table_version = 0;  // the stage table it needs (receive_table), 0: none
  std::vector<uint32_t> shards;
  // A place in a reduction chain (CoordinatorLink::assign_chain); shards is then a contiguous
  // range. prev: the worker whose sum of the shards before ours we add to (-1: we are first, the
  // sum starts at zero); next: the worker we pass our sum to (-1: the coordinator).
  bool chain = false;
  int64_t prev = -1, next = -1;
  bool next_shared = false;  // the next worker (or the coordinator) maps our segment
};

enum class FoldStatus {
  complete,    // every chunk of the predecessor's sum arrived (and was handed to on_chunk)
  superseded,  // an assignment or control came meanwhile (next() returns it): the chain is given up
  timeout,
  coordinator_gone,
};

struct Control {
  ControlKind kind = ControlKind::stop;
  uint64_t step = 0;
  std::string reason;
};

struct WorkerEvent {
  enum class Kind { none, assignment, control, coordinator_gone };
  Kind kind = Kind::none;  // none: timed out
  Assignment assignment;
  Control control;
};

enum class ParamStatus {
  complete,    // dest holds the requested version, bit for bit
  superseded,  // a newer version arrived (and is being, or has been, assembled in dest)
  timeout,
  coordinator_gone,
};

// The worker's end. Owns its DDS participant.
class WorkerLink {
 public:
  WorkerLink(const CommConfig& cfg, const WorkerOptions& opt);
  ~WorkerLink();
  WorkerLink(const WorkerLink&) = delete;
  WorkerLink& operator=(const WorkerLink&) = delete;

  // Finds the coordinator, sends Join (repeated until answered), then does the ready handshake.
  // Throws covar::Error when refused (with the coordinator's reason) or on timeout.
  Admission join(Millis timeout);

  // The next assignment or control for this worker, or coordinator_gone (once), or none on
  // timeout. Assignments of other workers are skipped silently.
  WorkerEvent next(Millis timeout);

  // The worker's parameter buffer (size = Admission::param_count), given once after join(): from
  // then on next() also drains arriving parameter chunks into it, so a worker that gets no
  // shards for a while does not pile up every published version in its DDS reader. Chunks are
  // only written into it while the worker is inside next() or receive_parameters().
  void attach_parameters(std::span<float> dest);
  // Assembles parameter version `version` into dest (size = Admission::param_count; attaches
  // it), or finds it in the coordinator's shared memory: parameters() says where it is. The
  // version's own size, parameters_floats(), may be smaller (stages differ). Pass the same buffer
  // every time: a newer version that arrives while waiting is assembled into it and reported as
  // superseded; asking again for that version then returns at once.
  ParamStatus receive_parameters(uint64_t version, std::span<float> dest, Millis timeout);
  // The newest complete version (-1: none), its floats, and where it is: in the attached buffer,
  // or, for a worker on the coordinator's host, in the coordinator's shared memory (valid until
  // the next call of receive_parameters or next()).
  int64_t parameters_version() const;
  std::span<const float> parameters() const;
  size_t parameters_floats() const;
  // The stage table (CoordinatorLink::publish_table), assembled into a buffer of the worker's own
  // (its size bounds what is accepted) the same way: attach it once, receive the version an
  // assignment names.
  void attach_table(std::span<float> dest);
  ParamStatus receive_table(uint64_t version, std::span<float> dest, Millis timeout);
  int64_t table_version() const;
  size_t table_floats() const;

  // Sends the gradient of one shard (grad.size() = the step's size, see begin_step), chunked
  // (blocks until handed to DDS; grad may be reused when it returns).
  void send_gradient(uint64_t step, uint32_t shard, uint64_t param_version, std::span<const float> grad,
                     const ShardLoss& loss);
  // Sends only chunks [chunk_begin, chunk_end) of the shard's gradient (grad is still the whole
  // vector), so a backward pass can ship ranges of the arena as soon as they are final, overlapping
  // transfer with compute. loss must be final (it is known after the forward pass) and the same for
  // every call of a shard. Chunk i covers floats [i*chunk_floats, min(P, (i+1)*chunk_floats)).
  void send_gradient_chunks(uint64_t step, uint32_t shard, uint64_t param_version, std::span<const float> grad,
                            const ShardLoss& loss, size_t chunk_begin, size_t chunk_end);
  // Chain reduction (Assignment::chain). A shard's report to the coordinator.
  void send_report(uint64_t step, uint32_t shard, uint64_t param_version, const ShardLoss& loss, bool nonfinite);
  // Whether the next worker of chain assignment `a` can be reached (its fold reader matched, waiting
  // up to timeout); when it cannot, tells the coordinator so, which then gives the chain up.
  bool reach_next(const Assignment& a, Millis timeout);
  // Sends chunks [chunk_begin, chunk_end) of this worker's sum (the sum of shards [0, our end)) to
  // the assignment's next worker (after reach_next() said it is reached), or to the coordinator
  // when it has none.
  void send_fold(const Assignment& a, std::span<const float> sum, size_t chunk_begin, size_t chunk_end);
  // What receive_fold does with each chunk i of the predecessor's sum, in arrival order: take(i,
  // src), src being the chunk's floats (already copied into dest's chunk i when they came over DDS;
  // where they lie in the predecessor's shared memory otherwise, and take then writes dest's chunk
  // from them), then pass_on(i), once chunk i may go on (over shared memory, only after the
  // predecessor's stamp was found unchanged by what take read).
  struct FoldSink {
    std::function<void(size_t, const float*)> take;
    std::function<void(size_t)> pass_on;
  };
  // Receives the predecessor's sum of assignment `a` for dest (dest.size() floats: the step's
  // gradient size).
  FoldStatus receive_fold(const Assignment& a, std::span<float> dest, const FoldSink& sink, Millis timeout);
  // Where a chain's sum should be added up (Assignment::chain): this worker's shared-memory segment
  // when it is on the coordinator's host (then send_fold passes only a notice through DDS), else
  // empty (keep the sum anywhere; it goes over DDS). Its size is Admission::param_count.
  std::span<float> shared_sum_buffer();
  size_t chunk_count(size_t floats) const;  // chunks of a vector of that many floats
  size_t chunk_floats() const;

  bool coordinator_alive() const;
  uint32_t worker_id() const;
  uint32_t domain_id() const;
  const Counters& counters() const;

  struct Impl;
  Impl& impl() { return *impl_; }  // for comm/inject.h (tests)

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace covar::comm
