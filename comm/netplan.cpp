#include "comm/netplan.h"

#include <arpa/inet.h>
#include <expat.h>
#include <ifaddrs.h>
#include <net/if.h>
#include <netinet/in.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <cstring>

#include <fmt/format.h>
#include <fmt/ranges.h>

#include "core/error.h"

namespace covar::comm {

namespace {

int interface_mtu(const std::string& name) {
  const int fd = ::socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return 0;
  ifreq r{};
  std::strncpy(r.ifr_name, name.c_str(), IFNAMSIZ - 1);
  const int mtu = ::ioctl(fd, SIOCGIFMTU, &r) == 0 ? r.ifr_mtu : 0;
  ::close(fd);
  return mtu;
}

bool parse_ipv4(std::string_view s, in_addr& out) {
  const std::string z(s);
  return ::inet_pton(AF_INET, z.c_str(), &out) == 1;
}

std::string list(const std::vector<NetInterface>& v) {
  std::vector<std::string> s;
  for (const auto& i : v) s.push_back(i.name + " " + i.address);
  return fmt::format("{}", fmt::join(s, ", "));
}

bool iequal(std::string_view a, std::string_view b) {
  return a.size() == b.size() && std::equal(a.begin(), a.end(), b.begin(), [](char x, char y) {
           return std::tolower(static_cast<unsigned char>(x)) == std::tolower(static_cast<unsigned char>(y));
         });
}

bool is_loopback_name_or_address(const std::string& s) {
  in_addr a{};
  if (parse_ipv4(s, a)) return (ntohl(a.s_addr) >> 24) == 127;
  return s == "lo";
}

}  // namespace

std::vector<NetInterface> host_interfaces() {
  ifaddrs* head = nullptr;
  if (::getifaddrs(&head) != 0) fail("cannot list this host's network interfaces: {}", std::strerror(errno));
  std::vector<NetInterface> out;
  for (ifaddrs* p = head; p; p = p->ifa_next) {
    if (!p->ifa_addr || p->ifa_addr->sa_family != AF_INET || !(p->ifa_flags & IFF_UP)) continue;
    char buf[INET_ADDRSTRLEN] = {};
    ::inet_ntop(AF_INET, &reinterpret_cast<const sockaddr_in*>(p->ifa_addr)->sin_addr, buf, sizeof buf);
    NetInterface i;
    i.name = p->ifa_name;
    i.address = buf;
    i.mtu = interface_mtu(i.name);
    i.loopback = (p->ifa_flags & IFF_LOOPBACK) != 0;
    out.push_back(i);
  }
  ::freeifaddrs(head);
  return out;
}

NetInterface find_interface(std::string_view name_or_address) {
  const auto all = host_interfaces();
  for (const auto& i : all)
    if (i.name == name_or_address || i.address == name_or_address) return i;
  fail("no network interface or IPv4 address '{}' on this host (there are: {})", name_or_address, list(all));
}

NetInterface interface_towards(std::string_view remote) {
  in_addr a{};
  if (!parse_ipv4(remote, a)) fail("'{}' is not an IPv4 address (the coordinator's address in the join file)", remote);
  const int fd = ::socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
  if (fd < 0) fail("cannot open a UDP socket: {}", std::strerror(errno));
  sockaddr_in to{};
  to.sin_family = AF_INET;
  to.sin_port = htons(7400);  // connect() on UDP only picks the route; nothing is sent
  to.sin_addr = a;
  sockaddr_in local{};
  socklen_t len = sizeof local;
  const bool ok = ::connect(fd, reinterpret_cast<const sockaddr*>(&to), sizeof to) == 0 &&
                  ::getsockname(fd, reinterpret_cast<sockaddr*>(&local), &len) == 0;
  const int err = errno;
  ::close(fd);
  if (!ok) fail("no route from this host to {}: {}", remote, std::strerror(err));
  char buf[INET_ADDRSTRLEN] = {};
  ::inet_ntop(AF_INET, &local.sin_addr, buf, sizeof buf);
  return find_interface(buf);
}

std::string network_xml(const NetInterface& iface, const std::vector<std::string>& peers, int lease_ms) {
  // Fragments that fit the MTU (IPv4 + UDP + RTPS headers: 156 bytes; Cyclone's own default for
  // 1500 is 1344); datagrams of up to ~11 fragments, as Cyclone's defaults.
  const int mtu = iface.mtu > 0 ? iface.mtu : 1500;
  const int frag = std::clamp((mtu - 156) & ~15, 512, 60000);
  const int msg = std::clamp(std::max(frag, 14720), frag, 65500);
  // Loss recovery in milliseconds, not Cyclone's 100 ms before a NACK and 3 s before another: a
  // step waits for every one of thousands of fragments (docs/multihost.md, "Loss").
  std::string peer_xml;
  for (const auto& p : peers) peer_xml += fmt::format("        <Peer Address=\"{}\"/>\n", p);
  return fmt::format(R"(<?xml version="1.0" encoding="UTF-8"?>
<!-- Made by covar (comm/netplan.cpp) for interface {0} ({1}, MTU {2}). -->
<CycloneDDS xmlns="https://cdds.io/config">
  <Domain Id="any">
    <General>
      <Interfaces>
        <NetworkInterface address="{1}" multicast="false"/>
      </Interfaces>
      <AllowMulticast>false</AllowMulticast>
      <MaxMessageSize>{3}B</MaxMessageSize>
      <FragmentSize>{4}B</FragmentSize>
    </General>
    <Discovery>
      <Peers>
{5}      </Peers>
      <ParticipantIndex>auto</ParticipantIndex>
      <MaxAutoParticipantIndex>23</MaxAutoParticipantIndex>
      <LeaseDuration>{6}ms</LeaseDuration>
    </Discovery>
    <Internal>
      <SocketReceiveBufferSize min="default" max="32MiB"/>
      <HeartbeatInterval min="2ms" minsched="5ms" max="100ms">10ms</HeartbeatInterval>
      <NackDelay>2ms</NackDelay>
      <AutoReschedNackDelay>50ms</AutoReschedNackDelay>
    </Internal>
  </Domain>
</CycloneDDS>
)",
                     iface.name, iface.address, mtu, msg, frag, peer_xml, lease_ms > 0 ? lease_ms : 1000);
}

namespace {
struct XmlState {
  XmlNetwork net;
  std::vector<std::string> path;  // element names from the root
  std::string text;
};

const char* attr(const XML_Char** a, const char* name) {
  for (; a && a[0]; a += 2)
    if (iequal(a[0], name)) return a[1];
  return nullptr;
}

void on_start(void* u, const XML_Char* el, const XML_Char** a) {
  auto& st = *static_cast<XmlState*>(u);
  st.path.emplace_back(el);
  st.text.clear();
  auto get = [&](const char* n) {
    const char* v = attr(a, n);
    return v ? std::string(v) : std::string();
  };
  if (iequal(el, "Domain")) {
    const char* id = attr(a, "Id");
    st.net.domain_ids.emplace_back(id ? id : "any");
  } else if (iequal(el, "NetworkInterface")) {
    st.net.interfaces.push_back({get("name"), get("address"), get("multicast"), get("autodetermine")});
  } else if (iequal(el, "Peer")) {
    st.net.peers.push_back(get("Address"));
  }
}

void on_end(void* u, const XML_Char* el) {
  auto& st = *static_cast<XmlState*>(u);
  std::string t = st.text;
  t.erase(0, t.find_first_not_of(" \t\r\n"));
  t.erase(t.find_last_not_of(" \t\r\n") + 1);
  if (iequal(el, "AllowMulticast"))
    st.net.allow_multicast = t;
  else if (iequal(el, "NetworkInterfaceAddress"))
    st.net.interfaces.push_back({"", t, "", ""});
  st.text.clear();
  if (!st.path.empty()) st.path.pop_back();
}

void on_text(void* u, const XML_Char* s, int n) {
  static_cast<XmlState*>(u)->text.append(s, static_cast<size_t>(n));
}
}  // namespace

XmlNetwork read_xml_network(const std::string& xml, const std::string& where) {
  XmlState st;
  XML_Parser p = XML_ParserCreate(nullptr);
  if (!p) fail("{}: cannot create an XML parser", where);
  XML_SetUserData(p, &st);
  XML_SetElementHandler(p, on_start, on_end);
  XML_SetCharacterDataHandler(p, on_text);
  const bool ok = XML_Parse(p, xml.data(), static_cast<int>(xml.size()), 1) == XML_STATUS_OK;
  const std::string err = ok ? "" : XML_ErrorString(XML_GetErrorCode(p));
  const auto line = XML_GetCurrentLineNumber(p);
  XML_ParserFree(p);
  if (!ok) fail("{}: line {}: not valid XML ({})", where, line, err);
  return st.net;
}

void check_user_xml(const std::string& xml, const std::string& where, uint32_t domain,
                    const std::vector<std::string>& allowed) {
  const XmlNetwork n = read_xml_network(xml, where);
  // Cyclone applies a <Domain> element only to a matching domain id; for ours it would fall back
  // to defaults (every interface, multicast).
  const bool covered = std::any_of(n.domain_ids.begin(), n.domain_ids.end(), [&](const std::string& id) {
    return iequal(id, "any") || id == std::to_string(domain);
  });
  if (!covered)
    fail(
        "{}: no <Domain Id=\"any\"> (nor Id=\"{}\") element; covar picks the domain from the run id, and Cyclone "
        "would use its defaults (all interfaces, multicast) for it",
        where, domain);
  if (!iequal(n.allow_multicast, "false"))
    fail("{}: multicast is {} (<General><AllowMulticast> must be false: covar discovers peers by unicast only)", where,
         n.allow_multicast.empty() ? "Cyclone's default, on" : "'" + n.allow_multicast + "'");
  if (n.interfaces.empty())
    fail("{}: names no <NetworkInterface>: Cyclone would choose the interfaces itself (name each one)", where);
  for (const auto& i : n.interfaces) {
    const std::string id = !i.name.empty() ? i.name : i.address;
    if (id.empty()) fail("{}: a <NetworkInterface> with neither name nor address", where);
    if (iequal(i.multicast, "true"))
      fail("{}: interface '{}' has multicast=\"true\" (covar uses unicast only)", where, id);
    if (iequal(i.autodetermine, "true"))
      fail("{}: interface '{}' has autodetermine=\"true\": name the interface itself", where, id);
    if (is_loopback_name_or_address(id)) continue;
    const bool listed = std::any_of(allowed.begin(), allowed.end(),
                                    [&](const std::string& a) { return a == i.name || a == i.address; });
    if (!listed)
      fail(
          "{}: sends on interface '{}', which dds.interfaces does not name (a run across hosts names its interfaces "
          "explicitly: dds.interfaces = [\"{}\"])",
          where, id, id);
  }
}

}  // namespace covar::comm
