#include "comm/session.h"

// Inlined, so it is compiled with covar's -march flags (AVX2/AVX-512) rather than the
// distribution library's baseline build; the hash value is the same either way.
#define XXH_INLINE_ALL
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"  // GCC 12 false positive in its AVX-512 headers
#include <xxhash.h>
#pragma GCC diagnostic pop

#include <algorithm>
#include <cstring>
#include <new>

#include "core/error.h"
#include "core/log.h"

namespace covar::comm::detail {

uint64_t checksum(const float* p, size_t n) {
  return XXH3_64bits(p, n * sizeof(float));
}

uint64_t checksum_bytes(const void* p, size_t bytes) {
  return XXH3_64bits(p, bytes);
}

namespace {

uint32_t pick_domain(const CommConfig& c) {
  validate_run_id(c.run_id);
  if (c.chunk_bytes < (64u << 10) || c.chunk_bytes > (4u << 20) || c.chunk_bytes % 4 != 0)
    fail("dds.chunk_bytes = {} must be a multiple of 4 between 65536 and 4194304", c.chunk_bytes);
  if (c.domain_id >= 0) return static_cast<uint32_t>(c.domain_id);
  return domain_for_run(c.run_id);
}

dds::Entity topic(dds_entity_t pp, const dds_topic_descriptor_t* desc, const char* name, const dds_qos_t* q) {
  return dds::Entity(dds::check(dds_create_topic(pp, desc, name, q, nullptr), "create_topic"));
}

}  // namespace

dds::Entity Session::fold_topic(uint32_t id) const {
  const std::string name = "covar_fold_" + std::to_string(id);
  return topic(domain.participant(), &covar_wire_GradChunk_desc, name.c_str(), qos.get());
}

Session::Session(const CommConfig& c)
    : cfg(c),
      domain_id(pick_domain(c)),
      chunk_floats(c.chunk_bytes / sizeof(float)),
      domain(domain_id, resolve_dds_xml(c)) {
  if (cfg.tune_malloc) tune_malloc_once();
  dds::Qos::reliable_keep_all(qos.get(), std::chrono::milliseconds(cfg.max_blocking_ms));
  dds::Qos::reliable_keep_last(wqos_bulk.get(), kBulkDepth, std::chrono::milliseconds(cfg.max_blocking_ms));
  dds::Qos::reliable_keep_last(wqos_small.get(), kSmallDepth, std::chrono::milliseconds(cfg.max_blocking_ms));
  // Second line of isolation (the first is the domain): every endpoint lives in the run's
  // partition, so a run whose id hashes to the same domain still never matches ours.
  dds::Qos part;
  std::string p = partition_for_run(cfg.run_id);
  dds_qset_partition1(part.get(), p.c_str());
  dds_entity_t pp = domain.participant();
  publisher = dds::Entity(dds::check(dds_create_publisher(pp, part.get(), nullptr), "create_publisher"));
  subscriber = dds::Entity(dds::check(dds_create_subscriber(pp, part.get(), nullptr), "create_subscriber"));
  t_join = topic(pp, &covar_wire_Join_desc, "covar_join", qos.get());
  t_reply = topic(pp, &covar_wire_JoinReply_desc, "covar_join_reply", qos.get());
  t_ready = topic(pp, &covar_wire_Ready_desc, "covar_ready", qos.get());
  t_assign = topic(pp, &covar_wire_Assignment_desc, "covar_assignment", qos.get());
  t_params = topic(pp, &covar_wire_ParamChunk_desc, "covar_params", qos.get());
  t_grad = topic(pp, &covar_wire_GradChunk_desc, "covar_grad", qos.get());
  t_control = topic(pp, &covar_wire_Control_desc, "covar_control", qos.get());
  spdlog::debug("comm: run {} on DDS domain {} partition {}", cfg.run_id, domain_id, p);
}

}  // namespace covar::comm::detail
