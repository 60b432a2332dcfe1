#include "comm/dds.h"

#include <map>
#include <mutex>

#include "core/error.h"

namespace covar::comm::dds {

dds_return_t check(dds_return_t rc, const char* what) {
  if (rc < 0) fail("DDS {} failed: {}", what, dds_strretcode(rc));
  return rc;
}

Entity& Entity::operator=(Entity&& o) noexcept {
  if (this != &o) {
    reset();
    h_ = o.h_;
    o.h_ = 0;
  }
  return *this;
}

void Entity::reset() {
  if (h_ > 0) dds_delete(h_);
  h_ = 0;
}

void Qos::reliable_keep_all(dds_qos_t* q, std::chrono::milliseconds max_blocking) {
  dds_qset_reliability(q, DDS_RELIABILITY_RELIABLE, DDS_MSECS(max_blocking.count()));
  dds_qset_history(q, DDS_HISTORY_KEEP_ALL, 0);
  dds_qset_durability(q, DDS_DURABILITY_VOLATILE);
  // Liveliness stays AUTOMATIC: a writer is alive while its participant renews its lease
  // (Discovery/LeaseDuration in the XML).
  dds_qset_liveliness(q, DDS_LIVELINESS_AUTOMATIC, DDS_INFINITY);
}

void Qos::reliable_keep_last(dds_qos_t* q, int depth, std::chrono::milliseconds max_blocking) {
  reliable_keep_all(q, max_blocking);
  dds_qset_history(q, DDS_HISTORY_KEEP_LAST, depth);
}

Guid to_guid(const dds_guid_t& g) {
  Guid r;
  std::memcpy(r.v.data(), g.v, 16);
  return r;
}

namespace {
// Cyclone allows one domain object per id per process; links of one process (the in-process
// trainer, tests) share it, with the same XML.
struct DomainRef {
  Entity domain;
  std::string xml;
  int refs = 0;
};
std::mutex domains_mutex;
std::map<uint32_t, DomainRef>& domains() {
  static std::map<uint32_t, DomainRef> m;
  return m;
}
}  // namespace

Domain::Domain(uint32_t domain_id, const std::string& xml) : id_(domain_id) {
  {
    std::lock_guard lock(domains_mutex);
    DomainRef& d = domains()[domain_id];
    if (d.refs == 0) {
      d.domain = Entity(check(dds_create_domain(domain_id, xml.c_str()), "create_domain"));
      d.xml = xml;
    } else if (d.xml != xml) {
      fail("DDS domain {} is already in use in this process with a different configuration", domain_id);
    }
    ++d.refs;
  }
  try {
    participant_ = Entity(check(dds_create_participant(domain_id, nullptr, nullptr), "create_participant"));
    dds_guid_t g;
    check(dds_get_guid(participant_.get(), &g), "get_guid");
    guid_ = to_guid(g);
  } catch (...) {
    release();
    throw;
  }
}

void Domain::release() {
  std::lock_guard lock(domains_mutex);
  auto it = domains().find(id_);
  if (it != domains().end() && --it->second.refs == 0) domains().erase(it);
}

Domain::~Domain() {
  participant_.reset();
  release();
}

WriterBase::WriterBase(dds_entity_t publisher, dds_entity_t topic, const dds_qos_t* qos) {
  w_ = Entity(check(dds_create_writer(publisher, topic, qos, nullptr), "create_writer"));
  check(dds_set_status_mask(w_.get(), DDS_PUBLICATION_MATCHED_STATUS), "set_status_mask");
}

uint32_t WriterBase::matched_count() const {
  dds_publication_matched_status_t st;
  check(dds_get_publication_matched_status(w_.get(), &st), "get_publication_matched_status");
  return st.current_count;
}

bool WriterBase::matches_participant(const Guid& p) const {
  for (const Guid& g : matched_participants())
    if (g == p) return true;
  return false;
}

std::vector<Guid> WriterBase::matched_participants() const {
  std::vector<dds_instance_handle_t> hs(64);
  dds_return_t n = check(dds_get_matched_subscriptions(w_.get(), hs.data(), hs.size()), "get_matched_subscriptions");
  if (static_cast<size_t>(n) > hs.size()) {
    hs.resize(static_cast<size_t>(n));
    n = check(dds_get_matched_subscriptions(w_.get(), hs.data(), hs.size()), "get_matched_subscriptions");
    n = std::min<dds_return_t>(n, static_cast<dds_return_t>(hs.size()));
  }
  std::vector<Guid> r;
  for (dds_return_t i = 0; i < n; ++i) {
    dds_builtintopic_endpoint_t* ep = dds_get_matched_subscription_data(w_.get(), hs[i]);
    if (!ep) continue;
    r.push_back(to_guid(ep->participant_key));
    dds_builtintopic_free_endpoint(ep);
  }
  return r;
}

void WriterBase::unregister(const void* sample) {
  check(dds_unregister_instance(w_.get(), sample), "unregister_instance");
}

void WriterBase::write_raw(const void* sample, const char* what) {
  dds_return_t rc = dds_write(w_.get(), sample);
  if (rc == DDS_RETCODE_TIMEOUT)
    fail(
        "DDS write timed out: a reader did not acknowledge within max_blocking_time (a stalled "
        "peer?)");
  check(rc, what);
}

ReaderBase::ReaderBase(dds_entity_t subscriber, dds_entity_t topic, const dds_qos_t* qos) {
  r_ = Entity(check(dds_create_reader(subscriber, topic, qos, nullptr), "create_reader"));
  // Status changes we wait for; data is waited for through the read condition (level-triggered).
  check(dds_set_status_mask(r_.get(), DDS_SUBSCRIPTION_MATCHED_STATUS | DDS_LIVELINESS_CHANGED_STATUS),
        "set_status_mask");
  cond_ = Entity(check(dds_create_readcondition(r_.get(), DDS_ANY_STATE), "create_readcondition"));
}

uint32_t ReaderBase::matched_count() const {
  dds_subscription_matched_status_t st;
  check(dds_get_subscription_matched_status(r_.get(), &st), "get_subscription_matched_status");
  return st.current_count;
}

Guid ReaderBase::sender(dds_instance_handle_t publication) {
  auto it = senders_.find(publication);
  if (it != senders_.end()) return it->second;
  dds_builtintopic_endpoint_t* ep = dds_get_matched_publication_data(r_.get(), publication);
  if (!ep) return {};
  Guid g = to_guid(ep->participant_key);
  dds_builtintopic_free_endpoint(ep);
  senders_.emplace(publication, g);
  return g;
}

std::vector<dds_instance_handle_t> ReaderBase::matched_publications() const {
  std::vector<dds_instance_handle_t> hs(64);
  for (;;) {
    dds_return_t n = check(dds_get_matched_publications(r_.get(), hs.data(), hs.size()), "get_matched_publications");
    if (static_cast<size_t>(n) <= hs.size()) {
      hs.resize(static_cast<size_t>(n));
      return hs;
    }
    hs.resize(static_cast<size_t>(n));
  }
}

bool ReaderBase::matches_participant(const Guid& p) const {
  for (dds_instance_handle_t h : matched_publications()) {
    dds_builtintopic_endpoint_t* ep = dds_get_matched_publication_data(r_.get(), h);
    if (!ep) continue;
    bool same = to_guid(ep->participant_key) == p;
    dds_builtintopic_free_endpoint(ep);
    if (same) return true;
  }
  return false;
}

bool ReaderBase::take_raw(void* sample, dds_sample_info_t& info) {
  void* buf[1] = {sample};
  dds_return_t n = check(dds_take(r_.get(), buf, &info, 1, 1), "take");
  return n > 0;
}

WaitSet::WaitSet(dds_entity_t participant) {
  ws_ = Entity(check(dds_create_waitset(participant), "create_waitset"));
}

void WaitSet::attach(dds_entity_t e, dds_attach_t arg) {
  check(dds_waitset_attach(ws_.get(), e, arg), "waitset_attach");
  ++n_;
}

std::vector<dds_attach_t> WaitSet::wait_until(Clock::time_point deadline) {
  std::vector<dds_attach_t> xs(n_ + 1);
  auto now = Clock::now();
  dds_duration_t rel =
      deadline <= now ? 0 : std::chrono::duration_cast<std::chrono::nanoseconds>(deadline - now).count();
  dds_return_t n = check(dds_waitset_wait(ws_.get(), xs.data(), xs.size(), rel), "waitset_wait");
  xs.resize(static_cast<size_t>(std::min<dds_return_t>(n, static_cast<dds_return_t>(xs.size()))));
  return xs;
}

}  // namespace covar::comm::dds
