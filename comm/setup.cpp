// Run isolation and configuration: run id rules, domain and partition of a run, the DDS XML.
#include <arpa/inet.h>

#include <malloc.h>
#include <algorithm>

#include <cstdio>
#include <fstream>
#include <optional>
#include <sstream>

#include "comm/comm.h"
#include "comm/netplan.h"
#include "comm/session.h"
#include "core/config.h"
#include "core/error.h"
#include "core/rng.h"

namespace covar::comm {

extern const char* const kLoopbackXml;  // generated from configs/dds/loopback.xml

void read_config(const ConfigNode& n, CommConfig& c) {
  n.read("config", c.dds_config);
  n.read_in_range("lease_ms", c.lease_ms, 0, 600000);
  uint64_t chunk = c.chunk_bytes;
  if (n.read("chunk_bytes", chunk)) {
    if (chunk < (64u << 10) || chunk > (4u << 20) || chunk % 4 != 0)
      n.fail("chunk_bytes", "must be a multiple of 4 between 65536 and 4194304");
    c.chunk_bytes = chunk;
  }
  n.read_in_range("max_blocking_ms", c.max_blocking_ms, 100, 600000);
  n.read_in_range("domain_id", c.domain_id, -1, 230);
  n.read("tune_malloc", c.tune_malloc);
  n.read("shared_memory", c.shared_memory);
  n.read("listen", c.listen);
  n.read("interfaces", c.interfaces);
  n.read("peers", c.peers);
  for (const std::string& p : c.peers)
    if (in_addr a{}; ::inet_pton(AF_INET, p.c_str(), &a) != 1)
      n.fail("peers", fmt::format("'{}' is not an IPv4 address (the other hosts of the run)", p));
  if (!c.peers.empty() && c.listen.empty())
    n.fail("peers", "needs dds.listen: the peers are added to the DDS configuration covar makes for it");
  if (!c.listen.empty() && !c.dds_config.empty())
    n.fail("listen", "give either dds.listen (covar makes the DDS XML) or dds.config (your own), not both");
  n.check_unknown();
}

void validate_run_id(std::string_view run_id) {
  if (run_id.empty() || run_id.size() > 48) fail("run id '{}' must have 1 to 48 characters", run_id);
  for (char ch : run_id) {
    bool ok = (ch >= 'a' && ch <= 'z') || (ch >= 'A' && ch <= 'Z') || (ch >= '0' && ch <= '9') || ch == '_' ||
              ch == '-' || ch == '.';
    if (!ok) fail("run id '{}' may only contain letters, digits, '_', '-' and '.'", run_id);
  }
}

uint32_t domain_for_run(std::string_view run_id) {
  const uint64_t h = fnv1a64(run_id);
  // Ports are 7410 + 250*domain + 2*index (+1); domain <= 100 keeps them below 32768.
  return 1 + static_cast<uint32_t>(h % 100);
}

std::string partition_for_run(std::string_view run_id) {
  return "covar." + std::string(run_id);
}

std::string make_join_token() {
  unsigned char b[16];
  FILE* f = std::fopen("/dev/urandom", "rb");
  if (!f || std::fread(b, 1, sizeof b, f) != sizeof b) {
    if (f) std::fclose(f);
    fail("cannot read /dev/urandom for a join token");
  }
  std::fclose(f);
  std::string s;
  for (unsigned char x : b) s += fmt::format("{:02x}", x);
  return s;
}

namespace {
// The interface a made-up XML uses, or nullopt for the built-in loopback.
std::optional<NetInterface> chosen_interface(const CommConfig& c) {
  if (!c.listen.empty()) {
    NetInterface i = find_interface(c.listen);
    if (i.loopback) return std::nullopt;
    return i;
  }
  if (!c.coordinator.empty()) {
    NetInterface i = interface_towards(c.coordinator);
    if (i.loopback) return std::nullopt;
    return i;
  }
  return std::nullopt;
}

void substitute_lease(std::string& xml, int lease_ms, const std::string& where) {
  if (lease_ms <= 0) return;
  const std::string open = "<LeaseDuration>", close = "</LeaseDuration>";
  auto a = xml.find(open);
  auto b = a == std::string::npos ? a : xml.find(close, a);
  if (b == std::string::npos) fail("{}: dds.lease_ms is set but the DDS config has no <LeaseDuration> element", where);
  xml.replace(a + open.size(), b - a - open.size(), fmt::format("{}ms", lease_ms));
}
}  // namespace

std::string resolve_dds_xml(const CommConfig& c) {
  const uint32_t domain = c.domain_id >= 0 ? static_cast<uint32_t>(c.domain_id) : domain_for_run(c.run_id);
  if (!c.dds_config.empty()) {
    std::ifstream in(c.dds_config);
    if (!in) fail("{}: cannot open DDS config (dds.config)", c.dds_config);
    std::stringstream ss;
    ss << in.rdbuf();
    std::string xml = ss.str();
    check_user_xml(xml, c.dds_config, domain, c.interfaces);
    substitute_lease(xml, c.lease_ms, c.dds_config);
    return xml;
  }
  if (const auto iface = chosen_interface(c)) {
    // The coordinator lists itself (its local workers find it the same way as remote ones);
    // a worker lists the coordinator. Each learns the others from their discovery messages.
    std::vector<std::string> peers = {c.coordinator.empty() ? iface->address : c.coordinator};
    for (const std::string& p : c.peers)  // the other hosts (dds.peers): workers find each other
      if (p != iface->address && std::find(peers.begin(), peers.end(), p) == peers.end()) peers.push_back(p);
    return network_xml(*iface, peers, c.lease_ms);
  }
  std::string xml = kLoopbackXml;
  check_user_xml(xml, "built-in loopback.xml", domain, {});
  substitute_lease(xml, c.lease_ms, "built-in loopback.xml");
  return xml;
}

std::string describe_network(const CommConfig& c) {
  if (!c.dds_config.empty()) return "dds.config " + c.dds_config;
  const auto iface = chosen_interface(c);
  if (!iface) return "loopback";
  return fmt::format("{} {} (MTU {}){}", iface->name, iface->address, iface->mtu,
                     c.coordinator.empty() ? "" : " towards " + c.coordinator);
}

namespace detail {

void tune_malloc_once() {
  // DDS-NOTES: page faults dominate (~3.3 ms per fresh MiB). Keep MiB-sized blocks on the heap
  // and never trim it, so serialisation buffers freed by one chunk are reused by the next.
  static const bool done = [] {
    mallopt(M_MMAP_THRESHOLD, 64 << 20);
    mallopt(M_TRIM_THRESHOLD, 512 << 20);
    return true;
  }();
  (void)done;
}

}  // namespace detail
}  // namespace covar::comm
