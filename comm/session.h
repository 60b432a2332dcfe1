// What both ends of a run share: the run's domain and participant, its partition, its topics.
// INTERNAL to comm/.
#pragma once

#include <chrono>
#include <string>
#include <type_traits>

#include "comm/comm.h"
#include "comm/dds.h"

namespace covar::comm::detail {

void tune_malloc_once();
uint64_t checksum(const float* p, size_t n);
uint64_t checksum_bytes(const void* p, size_t bytes);  // the same hash, of bytes (may be unaligned)
inline size_t chunk_count_for(size_t total, size_t chunk_floats) {
  return total == 0 ? 1 : (total + chunk_floats - 1) / chunk_floats;
}

struct Session {
  explicit Session(const CommConfig& c);

  CommConfig cfg;
  uint32_t domain_id;
  size_t chunk_floats;
  dds::Domain domain;
  dds::Entity publisher, subscriber;  // both in partition "covar.<run id>"
  dds::Entity t_join, t_reply, t_ready, t_assign, t_params, t_grad, t_control;
  // Worker `id`'s own fold topic, "covar_fold_<id>": a chain's sums go only to the worker they are for.
  dds::Entity fold_topic(uint32_t id) const;
  dds::Qos qos;  // reliable, KEEP_ALL, max_blocking_time = cfg.max_blocking_ms: readers, topics
  // Writers: KEEP_LAST, so that no reader can hold a write up by not acknowledging (docs/protocol.md,
  // "Topics"). Depth: every protocol instance is written at most a few times before its reader has
  // it (a chunk once per step; an assignment a few times per step; control rarely).
  static constexpr int kBulkDepth = 4, kSmallDepth = 32;
  dds::Qos wqos_bulk, wqos_small;

  template <class T>
  dds::Writer<T> writer(const dds::Entity& topic) {
    constexpr bool bulk = std::is_same_v<T, covar_wire_ParamChunk> || std::is_same_v<T, covar_wire_GradChunk>;
    return dds::Writer<T>(publisher.get(), topic.get(), (bulk ? wqos_bulk : wqos_small).get());
  }
  template <class T>
  dds::Reader<T> reader(const dds::Entity& topic) {
    return dds::Reader<T>(subscriber.get(), topic.get(), qos.get());
  }
};

}  // namespace covar::comm::detail
