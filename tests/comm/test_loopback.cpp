// "Traffic only on loopback", checked on the wire: this test listens where a peer would, on a
// free participant index of the run's domain, receives the SPDP discovery message a covar
// participant sends, and parses the RTPS parameter list. Every locator the participant
// advertises (where peers are to send it data and discovery) must be UDPv4 127.0.0.1 and none
// may be multicast; the datagram itself must come from 127.0.0.1. With an interface other than
// lo, or multicast enabled, in the XML this fails. CYCLONEDDS_URI is pointed at a missing file
// meanwhile: the link must not read it.
#include <arpa/inet.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <chrono>
#include <cstdlib>
#include <cstring>
#include <optional>
#include <vector>

#include "comm/comm.h"

using namespace covar::comm;

namespace {

struct Locator {
  uint16_t pid;
  int32_t kind;
  uint32_t port;
  uint8_t addr[16];
};

uint16_t rd16(const uint8_t* p, bool le) {
  return le ? uint16_t(p[0] | p[1] << 8) : uint16_t(p[0] << 8 | p[1]);
}
uint32_t rd32(const uint8_t* p, bool le) {
  return le ? uint32_t(p[0]) | uint32_t(p[1]) << 8 | uint32_t(p[2]) << 16 | uint32_t(p[3]) << 24
            : uint32_t(p[0]) << 24 | uint32_t(p[1]) << 16 | uint32_t(p[2]) << 8 | uint32_t(p[3]);
}

// Locators in the SPDP DATA of an RTPS message; nullopt if it holds no SPDP participant data.
std::optional<std::vector<Locator>> spdp_locators(const uint8_t* m, size_t n) {
  if (n < 20 || std::memcmp(m, "RTPS", 4) != 0) return std::nullopt;
  size_t off = 20;
  while (off + 4 <= n) {
    uint8_t id = m[off], flags = m[off + 1];
    bool le = flags & 1;
    size_t len = rd16(m + off + 2, le);
    size_t body = off + 4;
    size_t end = len == 0 ? n : std::min(n, body + len);
    static const uint8_t kSpdpWriter[4] = {0x00, 0x01, 0x00, 0xc2};
    if (id == 0x15 && end >= body + 20 && std::memcmp(m + body + 8, kSpdpWriter, 4) == 0 && (flags & 0x04)) {
      size_t p = body + 4 + rd16(m + body + 2, le);  // octetsToInlineQos counts from after itself
      if (flags & 0x02) {                            // skip inline QoS up to its sentinel
        while (p + 4 <= end && rd16(m + p, le) != 1) p += 4 + rd16(m + p + 2, le);
        p += 4;
      }
      if (p + 4 > end) return std::nullopt;
      bool ple = m[p + 1] == 0x03;  // encapsulation PL_CDR_LE (0x0003) or PL_CDR_BE (0x0002)
      p += 4;
      std::vector<Locator> locs;
      while (p + 4 <= end) {
        uint16_t pid = rd16(m + p, ple) & 0x3fff, plen = rd16(m + p + 2, ple);
        if (pid == 1) break;  // sentinel
        if ((pid == 0x31 || pid == 0x32 || pid == 0x33 || pid == 0x48) && plen >= 24 && p + 4 + 24 <= end) {
          Locator l;
          l.pid = pid;
          l.kind = static_cast<int32_t>(rd32(m + p + 4, ple));
          l.port = rd32(m + p + 8, ple);
          std::memcpy(l.addr, m + p + 12, 16);
          locs.push_back(l);
        }
        p += 4 + plen;
      }
      return locs;
    }
    if (len == 0) break;
    off = body + len;
  }
  return std::nullopt;
}

}  // namespace

TEST(CommLoopback, ParticipantAdvertisesAndSendsOnlyLoopback) {
  std::string run = "t-lo-" + std::to_string(getpid());
  uint32_t domain = domain_for_run(run);
  // Listen where participant index 20 of this domain would receive unicast discovery.
  const uint16_t port = static_cast<uint16_t>(7410 + 250 * domain + 2 * 20);
  int fd = socket(AF_INET, SOCK_DGRAM, 0);
  ASSERT_GE(fd, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_port = htons(port);
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  ASSERT_EQ(bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a), 0) << "port " << port << " busy";

  setenv("CYCLONEDDS_URI", "file:///nonexistent/covar-must-not-read-this.xml", 1);
  CommConfig cfg;
  cfg.run_id = run;
  cfg.join_token = std::string(8, 't');  // (a literal here trips a GCC 12 -Wrestrict false positive)
  CoordinatorLink link(cfg, CoordinatorOptions{10, 1, ""});
  unsetenv("CYCLONEDDS_URI");
  ASSERT_EQ(link.domain_id(), domain);

  std::vector<Locator> locs;
  bool got = false;
  auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(20);
  while (!got && std::chrono::steady_clock::now() < deadline) {
    pollfd p{fd, POLLIN, 0};
    if (poll(&p, 1, 1000) <= 0) continue;
    uint8_t buf[65536];
    sockaddr_in from{};
    socklen_t fl = sizeof from;
    ssize_t n = recvfrom(fd, buf, sizeof buf, 0, reinterpret_cast<sockaddr*>(&from), &fl);
    if (n <= 0) continue;
    EXPECT_EQ(ntohl(from.sin_addr.s_addr), INADDR_LOOPBACK) << "datagram from a non-loopback address";
    if (auto l = spdp_locators(buf, static_cast<size_t>(n))) {
      locs = *l;
      got = true;
    }
  }
  close(fd);
  ASSERT_TRUE(got) << "no SPDP message arrived on 127.0.0.1:" << port;
  int unicast = 0;
  for (const Locator& l : locs) {
    EXPECT_TRUE(l.pid == 0x31 || l.pid == 0x32) << "a multicast locator is advertised (pid " << l.pid << ")";
    EXPECT_EQ(l.kind, 1) << "not a UDPv4 locator";
    static const uint8_t lo[16] = {0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 127, 0, 0, 1};
    EXPECT_EQ(std::memcmp(l.addr, lo, 16), 0) << "advertised address " << int(l.addr[12]) << "." << int(l.addr[13])
                                              << "." << int(l.addr[14]) << "." << int(l.addr[15]);
    unicast += l.pid == 0x31 || l.pid == 0x32;
  }
  EXPECT_GE(unicast, 2) << "expected default and metatraffic unicast locators";
}
