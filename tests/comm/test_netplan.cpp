// comm/netplan.h: the interfaces of this host, the XML covar makes for a run across hosts, and
// the checks a user's DDS XML must pass (issue 16 item 7, issue 18 item 1).
#include <gtest/gtest.h>

#include <cstdio>
#include <fstream>
#include <functional>
#include <sstream>

#include "comm/comm.h"
#include "comm/netplan.h"
#include "core/error.h"
#include "testing/error_of.h"

namespace {
using namespace covar::comm;
using covar::Error;

using covar::testing::error_of;

std::string read(const std::string& p) {
  std::ifstream f(p);
  std::stringstream s;
  s << f.rdbuf();
  return s.str();
}

const std::string kOk = R"(<CycloneDDS><Domain Id="any"><General>
  <Interfaces><NetworkInterface name="eth7" multicast="false"/></Interfaces>
  <AllowMulticast>false</AllowMulticast></General></Domain></CycloneDDS>)";

std::string with(std::string xml, const std::string& from, const std::string& to) {
  const auto at = xml.find(from);
  EXPECT_NE(at, std::string::npos) << from;
  return xml.replace(at, from.size(), to);
}

TEST(NetPlan, LoopbackIsFoundByNameAndByAddressAndIsTheRouteToItself) {
  const NetInterface lo = find_interface("lo");
  EXPECT_TRUE(lo.loopback);
  EXPECT_EQ(lo.address, "127.0.0.1");
  EXPECT_GT(lo.mtu, 0);
  EXPECT_EQ(find_interface("127.0.0.1").name, "lo");
  EXPECT_EQ(interface_towards("127.0.0.1").name, "lo");
  const std::string m = error_of([] { find_interface("covar-no-such-if"); });
  EXPECT_NE(m.find("no network interface or IPv4 address 'covar-no-such-if'"), std::string::npos) << m;
  EXPECT_NE(m.find("lo 127.0.0.1"), std::string::npos) << m;  // it lists what there is
  EXPECT_NE(error_of([] { interface_towards("not-an-address"); }).find("not an IPv4 address"), std::string::npos);
}

TEST(NetPlan, MadeXmlSendsOnOneInterfaceWithoutMulticastAndPassesTheUserChecks) {
  NetInterface i{"veth9", "10.77.0.2", 1500, false};
  const std::string xml = network_xml(i, {"10.77.0.1"}, 2500);
  EXPECT_NE(xml.find("<NetworkInterface address=\"10.77.0.2\" multicast=\"false\"/>"), std::string::npos) << xml;
  EXPECT_NE(xml.find("<Peer Address=\"10.77.0.1\"/>"), std::string::npos);
  EXPECT_NE(xml.find("<FragmentSize>1344B</FragmentSize>"), std::string::npos);  // Cyclone's own for 1500
  EXPECT_NE(xml.find("<LeaseDuration>2500ms</LeaseDuration>"), std::string::npos);
  const XmlNetwork n = read_xml_network(xml, "made");
  ASSERT_EQ(n.interfaces.size(), 1u);
  EXPECT_EQ(n.interfaces[0].address, "10.77.0.2");
  EXPECT_EQ(n.allow_multicast, "false");
  EXPECT_EQ(n.peers, std::vector<std::string>{"10.77.0.1"});
  EXPECT_NO_THROW(check_user_xml(xml, "made", 5, {"10.77.0.2"}));
  // Without naming the interface in dds.interfaces it is refused like any user XML.
  EXPECT_THROW(check_user_xml(xml, "made", 5, {}), Error);
  // Jumbo frames get bigger fragments, loopback the built-in's.
  i.mtu = 9000;
  EXPECT_NE(network_xml(i, {}, 0).find("<FragmentSize>8832B</FragmentSize>"), std::string::npos);
  i.mtu = 65536;
  EXPECT_NE(network_xml(i, {}, 0).find("<FragmentSize>60000B</FragmentSize>"), std::string::npos);
}

TEST(NetPlan, UserXmlThatCouldSendElsewhereIsRefusedWithOneLine) {
  const uint32_t d = 9;
  EXPECT_NO_THROW(check_user_xml(kOk, "ok.xml", d, {"eth7"}));
  struct Case {
    std::string xml, says;
  } cases[] = {
      {with(kOk, "<AllowMulticast>false</AllowMulticast>", ""), "multicast is Cyclone's default, on"},
      {with(kOk, "<AllowMulticast>false", "<AllowMulticast>spdp"), "multicast is 'spdp'"},
      {with(kOk, R"(multicast="false")", R"(multicast="true")"), "interface 'eth7' has multicast=\"true\""},
      {with(kOk, R"(multicast="false")", R"(autodetermine="true")"), "autodetermine"},
      {with(kOk, R"(<Interfaces><NetworkInterface name="eth7" multicast="false"/></Interfaces>)", ""),
       "names no <NetworkInterface>"},
      {with(kOk, R"(name="eth7")", R"(name="eth8")"), "sends on interface 'eth8', which dds.interfaces does not name"},
      {with(kOk, R"(Id="any")", R"(Id="3")"), "no <Domain Id=\"any\"> (nor Id=\"9\")"},
      {with(kOk, "</General>", ""), "not valid XML"},
  };
  for (const auto& c : cases) {
    const std::string m = error_of([&] { check_user_xml(c.xml, "user.xml", d, {"eth7"}); });
    EXPECT_NE(m.find("user.xml"), std::string::npos) << m;
    EXPECT_NE(m.find(c.says), std::string::npos) << "expected '" << c.says << "' in: " << m;
    EXPECT_EQ(m.find('\n'), std::string::npos) << m;
  }
  // Loopback needs no listing; a domain of its own id is covered.
  EXPECT_NO_THROW(check_user_xml(with(with(kOk, "eth7", "lo"), R"(Id="any")", R"(Id="9")"), "u", d, {}));
}

TEST(NetPlan, ShippedConfigsPassTheirOwnChecks) {
  const std::string dir = std::string(COVAR_SOURCE_DIR) + "/configs/dds/";
  EXPECT_NO_THROW(check_user_xml(read(dir + "loopback.xml"), "loopback.xml", 1, {}));
  // The multi-host example sends on eth0: accepted only where the run names it.
  const std::string multi = read(dir + "multihost.example.xml");
  EXPECT_NO_THROW(check_user_xml(multi, "multihost.example.xml", 1, {"eth0"}));
  EXPECT_NE(error_of([&] { check_user_xml(multi, "multihost.example.xml", 1, {}); }).find("'eth0'"), std::string::npos);
}

TEST(NetPlan, ResolvedXmlForAListenAddressOnLoopbackIsTheBuiltIn) {
  CommConfig c;
  c.run_id = "netplan";
  c.listen = "127.0.0.1";  // loopback: nothing to make
  const std::string a = resolve_dds_xml(c);
  EXPECT_NE(a.find("<NetworkInterface name=\"lo\" multicast=\"false\"/>"), std::string::npos);
  EXPECT_EQ(describe_network(c), "loopback");
  c.listen.clear();
  c.coordinator = "127.0.0.1";
  EXPECT_EQ(resolve_dds_xml(c), a);
  c.coordinator = "covar-no-such-host";
  EXPECT_THROW(resolve_dds_xml(c), Error);
}

}  // namespace
