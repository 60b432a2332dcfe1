// netem in user space, for the multi-host test on a kernel without sch_netem (these VMs have no
// qdisc that delays: no netem, fq or etf). It joins network interfaces as a hub: every Ethernet
// frame that arrives on one port goes out on every other port after a fixed delay, unless it is
// dropped at random (a host's stack ignores frames for other MAC addresses, so a hub is enough
// for a few hosts). Run it in the namespace that holds the hub ends of the hosts' veth pairs,
// instead of a bridge:
//   link_hub --delay-us 500 --loss-one-in 1000 --seed 1 --stats FILE IFACE...
// It prints "ready" once every port is open. On SIGTERM it writes "frames N dropped M
// held_us_min A held_us_max B send_errors E" to FILE and exits 0: the frames it received, those it
// dropped, the shortest and longest time a frame it sent on was held (measured from its arrival to
// its sending), and the sends that failed.
//
// A veth hands a packet socket frames whose UDP checksum the sender left to "hardware"
// (TP_STATUS_CSUMNOTREADY); sent on as they are, the receiver would drop them, so the hub
// computes those checksums (IPv4 UDP, the only traffic covar's DDS sends).
#include <arpa/inet.h>
#include <linux/if_packet.h>
#include <net/ethernet.h>
#include <net/if.h>
#include <netinet/ip.h>
#include <netinet/udp.h>
#include <poll.h>
#include <signal.h>
#include <sys/socket.h>
#include <unistd.h>

#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <deque>
#include <random>
#include <string>
#include <vector>

namespace {

using Clock = std::chrono::steady_clock;

volatile sig_atomic_t g_stop = 0;
void on_term(int) {
  g_stop = 1;
}

[[noreturn]] void die(const std::string& what) {
  std::fprintf(stderr, "link_hub: %s: %s\n", what.c_str(), std::strerror(errno));
  std::exit(1);
}

struct Frame {
  Clock::time_point arrived, due;
  size_t from;
  std::vector<uint8_t> bytes;
};

uint32_t sum16(const uint8_t* p, size_t n, uint32_t s) {
  for (size_t i = 0; i + 1 < n; i += 2) s += uint32_t(p[i]) << 8 | p[i + 1];
  if (n & 1) s += uint32_t(p[n - 1]) << 8;
  return s;
}

// The UDP checksum of an unfragmented IPv4 datagram in an Ethernet frame, filled in.
void fill_udp_checksum(std::vector<uint8_t>& f) {
  if (f.size() < sizeof(ether_header) + sizeof(iphdr)) return;
  const auto* eth = reinterpret_cast<const ether_header*>(f.data());
  if (ntohs(eth->ether_type) != ETHERTYPE_IP) return;
  uint8_t* ip = f.data() + sizeof(ether_header);
  const size_t ihl = size_t(ip[0] & 0x0f) * 4;
  const uint16_t frag = uint16_t(ip[6] << 8 | ip[7]);
  if (ip[9] != IPPROTO_UDP || (frag & 0x3fff) != 0) return;  // UDP, not a fragment
  const size_t total = size_t(ip[2] << 8 | ip[3]);
  if (ihl < 20 || total < ihl + 8 || sizeof(ether_header) + total > f.size()) return;
  uint8_t* udp = ip + ihl;
  const size_t len = total - ihl;
  udp[6] = udp[7] = 0;
  uint32_t s = sum16(ip + 12, 8, 0);  // source and destination addresses
  s += IPPROTO_UDP + uint32_t(len);
  s = sum16(udp, len, s);
  while (s >> 16) s = (s & 0xffff) + (s >> 16);
  uint16_t c = uint16_t(~s);
  if (c == 0) c = 0xffff;
  udp[6] = uint8_t(c >> 8);
  udp[7] = uint8_t(c);
}

int open_port(const char* name) {
  const int fd = ::socket(AF_PACKET, SOCK_RAW, htons(ETH_P_ALL));
  if (fd < 0) die("socket(AF_PACKET)");
  const unsigned idx = ::if_nametoindex(name);
  if (idx == 0) die(std::string("no interface ") + name);
  sockaddr_ll a{};
  a.sll_family = AF_PACKET;
  a.sll_protocol = htons(ETH_P_ALL);
  a.sll_ifindex = int(idx);
  if (::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0) die(std::string("bind ") + name);
  packet_mreq mr{};
  mr.mr_ifindex = int(idx);
  mr.mr_type = PACKET_MR_PROMISC;
  if (::setsockopt(fd, SOL_PACKET, PACKET_ADD_MEMBERSHIP, &mr, sizeof mr) != 0) die("PACKET_ADD_MEMBERSHIP");
  const int one = 1;
  if (::setsockopt(fd, SOL_PACKET, PACKET_AUXDATA, &one, sizeof one) != 0) die("PACKET_AUXDATA");
  if (::setsockopt(fd, SOL_PACKET, PACKET_IGNORE_OUTGOING, &one, sizeof one) != 0) die("PACKET_IGNORE_OUTGOING");
  return fd;
}

}  // namespace

int main(int argc, char** argv) {
  long delay_us = 0, loss_one_in = 0;
  uint64_t seed = 1;
  std::string stats;
  std::vector<std::string> names;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    const bool has = i + 1 < argc;
    if (a == "--delay-us" && has)
      delay_us = std::atol(argv[++i]);
    else if (a == "--loss-one-in" && has)
      loss_one_in = std::atol(argv[++i]);
    else if (a == "--seed" && has)
      seed = std::strtoull(argv[++i], nullptr, 10);
    else if (a == "--stats" && has)
      stats = argv[++i];
    else
      names.push_back(a);
  }
  if (names.size() < 2 || delay_us < 0 || loss_one_in < 0) {
    std::fprintf(stderr, "usage: link_hub [--delay-us N] [--loss-one-in N] [--seed N] [--stats FILE] IFACE IFACE...\n");
    return 2;
  }
  struct sigaction sa {};
  sa.sa_handler = on_term;  // no SA_RESTART: poll returns EINTR
  ::sigaction(SIGTERM, &sa, nullptr);
  ::sigaction(SIGINT, &sa, nullptr);

  std::vector<pollfd> ports;
  for (const auto& n : names) ports.push_back({open_port(n.c_str()), POLLIN, 0});
  std::printf("ready\n");
  std::fflush(stdout);

  std::mt19937_64 rng(seed);
  std::deque<Frame> queue;  // due times only grow: the delay is fixed
  const auto delay = std::chrono::microseconds(delay_us);
  uint64_t frames = 0, dropped = 0, send_errors = 0;
  int64_t held_min_us = -1, held_max_us = 0;
  std::vector<uint8_t> buf(1 << 17);
  alignas(cmsghdr) char control[CMSG_SPACE(sizeof(tpacket_auxdata))];
  while (!g_stop) {
    // Send what is due.
    const auto now = Clock::now();
    while (!queue.empty() && queue.front().due <= now) {
      const Frame& f = queue.front();
      for (size_t p = 0; p < ports.size(); ++p)
        if (p != f.from && ::send(ports[p].fd, f.bytes.data(), f.bytes.size(), 0) < 0) ++send_errors;
      const int64_t held = std::chrono::duration_cast<std::chrono::microseconds>(Clock::now() - f.arrived).count();
      held_min_us = held_min_us < 0 ? held : std::min(held_min_us, held);
      held_max_us = std::max(held_max_us, held);
      queue.pop_front();
    }
    timespec wait{0, 50'000'000};  // at most 50 ms, so that a stop is seen
    if (!queue.empty()) {
      const int64_t ns = std::max<int64_t>(
          0, std::chrono::duration_cast<std::chrono::nanoseconds>(queue.front().due - Clock::now()).count());
      wait = {time_t(ns / 1'000'000'000), long(ns % 1'000'000'000)};
    }
    if (::ppoll(ports.data(), ports.size(), &wait, nullptr) < 0) {
      if (errno == EINTR) continue;
      die("ppoll");
    }
    for (size_t p = 0; p < ports.size(); ++p) {
      if (!(ports[p].revents & POLLIN)) continue;
      for (;;) {  // every frame waiting on this port
        iovec iov{buf.data(), buf.size()};
        msghdr m{};
        m.msg_iov = &iov;
        m.msg_iovlen = 1;
        m.msg_control = control;
        m.msg_controllen = sizeof control;
        const ssize_t n = ::recvmsg(ports[p].fd, &m, MSG_DONTWAIT);
        if (n < 0) {
          if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) break;
          die("recvmsg");
        }
        ++frames;
        if (loss_one_in > 0 && rng() % uint64_t(loss_one_in) == 0) {
          ++dropped;
          continue;
        }
        const auto arrived = Clock::now();
        Frame f{arrived, arrived + delay, p, std::vector<uint8_t>(buf.begin(), buf.begin() + n)};
        for (cmsghdr* c = CMSG_FIRSTHDR(&m); c; c = CMSG_NXTHDR(&m, c)) {
          if (c->cmsg_level != SOL_PACKET || c->cmsg_type != PACKET_AUXDATA) continue;
          tpacket_auxdata aux;
          std::memcpy(&aux, CMSG_DATA(c), sizeof aux);
          if (aux.tp_status & TP_STATUS_CSUMNOTREADY) fill_udp_checksum(f.bytes);
        }
        queue.push_back(std::move(f));
      }
    }
  }
  if (!stats.empty()) {
    if (FILE* s = std::fopen(stats.c_str(), "w")) {
      std::fprintf(s, "frames %llu dropped %llu held_us_min %lld held_us_max %lld send_errors %llu\n",
                   static_cast<unsigned long long>(frames), static_cast<unsigned long long>(dropped),
                   static_cast<long long>(std::max<int64_t>(0, held_min_us)), static_cast<long long>(held_max_us),
                   static_cast<unsigned long long>(send_errors));
      std::fclose(s);
    }
  }
  return 0;
}
