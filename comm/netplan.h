// Where a run's DDS traffic goes: the interfaces of this host, the XML covar makes for a run
// across hosts, and the checks a user's own DDS XML must pass (docs/multihost.md).
//
// covar never lets Cyclone choose: every config names the interfaces it sends on and turns
// multicast off. Three sources, in comm::resolve_dds_xml's order:
//   1. dds.config = FILE: the user's XML, checked here (multicast off, interfaces named, each
//      one loopback or listed in dds.interfaces, a <Domain> covering the run's id);
//   2. dds.listen (coordinator) or the join file's coordinator address (worker): made here, for
//      one interface of this host, unicast discovery to the coordinator;
//   3. neither: the built-in configs/dds/loopback.xml.
// IPv4 only.
#pragma once

#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

namespace covar::comm {

struct NetInterface {
  std::string name;     // "veth1"
  std::string address;  // "10.77.0.2"
  int mtu = 0;
  bool loopback = false;
};

// The interface of this host with that name or IPv4 address; fails with one line listing the
// interfaces there are.
NetInterface find_interface(std::string_view name_or_address);
// The interface this host's routing table uses to reach `remote` (an IPv4 address).
NetInterface interface_towards(std::string_view remote);
// Every IPv4 interface of this host that is up.
std::vector<NetInterface> host_interfaces();

// Cyclone XML that sends only on `iface`, with multicast off, unicast discovery to `peers`
// (addresses), fragments sized to the interface's MTU and the given lease.
std::string network_xml(const NetInterface& iface, const std::vector<std::string>& peers, int lease_ms);

// What a DDS XML says about where it sends (read with expat).
struct XmlNetwork {
  std::vector<std::string> domain_ids;  // each <Domain Id>, "any" when absent
  std::string allow_multicast;          // <General><AllowMulticast> text, "" when absent
  struct Iface {
    std::string name, address, multicast, autodetermine;
  };
  std::vector<Iface> interfaces;  // <NetworkInterface> and the older <NetworkInterfaceAddress>
  std::vector<std::string> peers;
};
// Fails naming `where` and the line when the XML does not parse.
XmlNetwork read_xml_network(const std::string& xml, const std::string& where);
// Fails with one line naming `where` unless the XML covers `domain`, has multicast off, names
// its interfaces, none with multicast, and each is loopback or in `allowed` (names or addresses,
// dds.interfaces).
void check_user_xml(const std::string& xml, const std::string& where, uint32_t domain,
                    const std::vector<std::string>& allowed);

}  // namespace covar::comm
