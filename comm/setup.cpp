// Run isolation and configuration: run id rules, domain and partition of a run, the DDS XML.
#include <malloc.h>

#include <cstdio>
#include <fstream>
#include <sstream>

#include "comm/comm.h"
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
  n.check_unknown();
}

void validate_run_id(std::string_view run_id) {
  if (run_id.empty() || run_id.size() > 48)
    fail("run id '{}' must have 1 to 48 characters", run_id);
  for (char ch : run_id) {
    bool ok = (ch >= 'a' && ch <= 'z') || (ch >= 'A' && ch <= 'Z') || (ch >= '0' && ch <= '9') ||
              ch == '_' || ch == '-' || ch == '.';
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

std::string resolve_dds_xml(const CommConfig& c) {
  std::string xml;
  if (c.dds_config.empty()) {
    xml = kLoopbackXml;
  } else {
    std::ifstream in(c.dds_config);
    if (!in) fail("{}: cannot open DDS config (dds.config)", c.dds_config);
    std::stringstream ss;
    ss << in.rdbuf();
    xml = ss.str();
  }
  // Cyclone applies a <Domain> element only to a matching domain id; for ours it would fall back
  // to defaults (every interface, multicast). Not tried, on purpose: insist that ours is covered.
  const std::string where = c.dds_config.empty() ? "built-in loopback.xml" : c.dds_config;
  const uint32_t domain =
      c.domain_id >= 0 ? static_cast<uint32_t>(c.domain_id) : domain_for_run(c.run_id);
  std::string bare;  // without comments
  for (size_t at = 0; at < xml.size();) {
    size_t open = xml.find("<!--", at);
    bare.append(xml, at, open == std::string::npos ? std::string::npos : open - at);
    if (open == std::string::npos) break;
    size_t close = xml.find("-->", open);
    at = close == std::string::npos ? xml.size() : close + 3;
  }
  bool covered = false;
  for (size_t at = bare.find("<Domain"); at != std::string::npos;
       at = bare.find("<Domain", at + 1)) {
    size_t end = bare.find('>', at);
    std::string tag = bare.substr(at, end == std::string::npos ? std::string::npos : end - at);
    if (tag.size() > 7 && tag[7] != ' ' && tag[7] != '\t' && tag[7] != '\n')
      continue;  // <DomainX...
    size_t id = tag.find("Id=\"");
    std::string v =
        id == std::string::npos ? "any" : tag.substr(id + 4, tag.find('"', id + 4) - id - 4);
    if (v == "any" || v == std::to_string(domain)) covered = true;
  }
  if (!covered)
    fail(
        "{}: no <Domain Id=\"any\"> (nor Id=\"{}\") element; covar picks the domain from the run "
        "id, and "
        "Cyclone would use its defaults (all interfaces, multicast) for it",
        where, domain);
  if (c.lease_ms > 0) {
    const std::string open = "<LeaseDuration>", close = "</LeaseDuration>";
    auto a = xml.find(open);
    auto b = a == std::string::npos ? a : xml.find(close, a);
    if (b == std::string::npos)
      fail("{}: dds.lease_ms is set but the DDS config has no <LeaseDuration> element", where);
    xml.replace(a + open.size(), b - a - open.size(), fmt::format("{}ms", c.lease_ms));
  }
  return xml;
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
