// The Impl structs behind CoordinatorLink and WorkerLink. INTERNAL to comm/ (and comm/inject.cpp).
#pragma once

#include <deque>
#include <map>
#include <set>
#include <vector>

#include "comm/comm.h"
#include "comm/session.h"

namespace covar::comm::detail {

// A sample of generated type T whose heap parts are owned here and freed once; a sequence
// payload gets `cap` floats up front (pre-faulted), which Cyclone fills in place on take.
template <class T>
struct Scratch {
  T s{};
  Scratch() = default;
  explicit Scratch(size_t cap) {
    s.payload._buffer = static_cast<float*>(dds_alloc(cap * sizeof(float)));
    std::memset(s.payload._buffer, 0, cap * sizeof(float));
    s.payload._maximum = static_cast<uint32_t>(cap);
    s.payload._length = 0;
    s.payload._release = true;
  }
  ~Scratch() { dds_sample_free(&s, dds::TopicTraits<T>::desc(), DDS_FREE_CONTENTS); }
  Scratch(const Scratch&) = delete;
  Scratch& operator=(const Scratch&) = delete;
};

inline constexpr size_t kMaxChunkFloats = 1u << 20;  // the IDL bound of the payload sequences

// Floats in chunk i of a vector of `total` floats.
inline size_t chunk_len(size_t i, size_t total, size_t cf) {
  size_t n = chunk_count_for(total, cf);
  return i + 1 < n ? cf : total - (n - 1) * cf;
}

void clear_status(dds_entity_t e);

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
    State state = State::admitted;
  };
  struct PendingReply {
    covar_wire_JoinReply msg{};
    dds::Guid to;
    dds::Clock::time_point deadline;
  };
  struct ShardState {
    int64_t worker = -1;  // assigned worker at the current step, -1: none
    uint64_t version = 0;
    std::vector<uint8_t> have;
    size_t received = 0;
    bool complete = false;
    LossStats loss;
  };

  void process(dds::Clock::time_point now);
  void on_join(const covar_wire_Join& j, const dds_sample_info_t& info, dds::Clock::time_point now);
  void on_ready(const covar_wire_Ready& r, const dds_sample_info_t& info);
  void on_grad(const covar_wire_GradChunk& g, const dds_sample_info_t& info);
  void check_liveliness();
  void flush_replies(dds::Clock::time_point now);
  void check_ready();
  void write_param_chunk(std::string_view run_id, uint64_t version, uint32_t chunk, uint32_t count,
                         uint64_t total, const float* p, size_t n, uint64_t sum);

  detail::Session s;
  CoordinatorOptions opt;
  size_t chunks;  // per vector of the full capacity (opt.param_count)
  dds::Reader<covar_wire_Join> join_r;
  dds::Writer<covar_wire_JoinReply> reply_w;
  dds::Reader<covar_wire_Ready> ready_r;
  dds::Writer<covar_wire_Assignment> assign_w;
  dds::Writer<covar_wire_ParamChunk> params_w;
  dds::Reader<covar_wire_GradChunk> grad_r;
  dds::Writer<covar_wire_Control> control_w;
  dds::WaitSet ws;

  std::vector<float> grads;  // (S, P): shard s at [s*P, (s+1)*P)
  std::vector<ShardState> shards;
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
  uint64_t control_seq = 0;
  detail::Scratch<covar_wire_GradChunk> gscratch;
};

struct WorkerLink::Impl {
  Impl(const CommConfig& cfg, const WorkerOptions& opt);

  void process_control_and_assignments();
  void drain_params();  // into dest, if attached
  void attach(float* d);
  void check_coordinator();
  bool process_param_chunk(const covar_wire_ParamChunk& c, const dds_sample_info_t& info);
  void write_join();

  detail::Session s;
  WorkerOptions opt;
  uint64_t nonce;
  dds::Writer<covar_wire_Join> join_w;
  dds::Reader<covar_wire_JoinReply> reply_r;
  dds::Writer<covar_wire_Ready> ready_w;
  dds::Reader<covar_wire_Assignment> assign_r;
  dds::Reader<covar_wire_ParamChunk> params_r;
  dds::Writer<covar_wire_GradChunk> grad_w;
  dds::Reader<covar_wire_Control> control_r;
  // Separate waitsets, so that data one call does not take (parameters while waiting for an
  // assignment) cannot keep another call's wait triggered.
  dds::WaitSet ws_join;    // replies, and every endpoint's matched status
  dds::WaitSet ws_next;    // assignments, control, control reader status
  dds::WaitSet ws_params;  // parameter chunks, parameter reader status

  bool admitted = false;
  bool params_in_next =
      false;  // ws_next also wakes on parameter chunks (once a buffer is attached)
  Admission adm;
  dds::Guid coord;
  bool coord_alive = false;
  bool coord_gone_reported = false;
  std::deque<WorkerEvent> pending;
  uint64_t last_step = 0;
  bool any_step = false;
  uint64_t last_control_seq = 0;

  // Parameter assembly into the caller's buffer.
  float* dest = nullptr;
  int64_t asm_version = -1;       // version being assembled, -1: none
  int64_t complete_version = -1;  // version complete in dest, -1: none
  std::vector<uint8_t> have;
  size_t received = 0;
  size_t chunks = 0;             // of a full-capacity vector
  uint64_t asm_floats = 0;       // floats of the version being assembled
  uint64_t complete_floats = 0;  // floats of the complete version
  detail::Scratch<covar_wire_ParamChunk> pscratch;
  Counters counters;
};

}  // namespace covar::comm
