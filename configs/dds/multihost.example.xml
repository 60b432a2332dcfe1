<?xml version="1.0" encoding="UTF-8"?>
<!--
  EXAMPLE ONLY: a covar run across hosts. Not used by default nor by any test.

  Copy it, edit the three marked places, and give it to every process of the run:
    covar train CONFIG.toml dds.config=/path/to/multihost.xml ...
    covar worker --join RUN_ID dds.config=/path/to/multihost.xml
  (every process of a run must use the same file: same domain rules, same peers).

  1. NetworkInterface: the interface (name or address) that faces the other hosts.
  2. Peers: every host of the run, by address. Unicast discovery only; no multicast.
  3. MaxMessageSize/FragmentSize: fragments must fit the link's MTU. The values here are
     Cyclone's own defaults for Ethernet (1344-byte fragments; datagrams of several fragments).

  Security: the join token is checked by covar but travels in clear text and DDS Security is not
  enabled. Use this only on a trusted network (or inside a VPN/tunnel). Open UDP ports
  7410..7460 + 250*domain on the firewall, for the domain the run id maps to (covar logs it).
-->
<CycloneDDS xmlns="https://cdds.io/config">
  <Domain Id="any">
    <General>
      <Interfaces>
        <!-- (1) the interface towards the other hosts -->
        <NetworkInterface name="eth0" multicast="false"/>
      </Interfaces>
      <AllowMulticast>false</AllowMulticast>
      <!-- (3) fragments that fit a 1500-byte Ethernet MTU -->
      <MaxMessageSize>14720B</MaxMessageSize>
      <FragmentSize>1344B</FragmentSize>
    </General>
    <Discovery>
      <Peers>
        <!-- (2) every host of the run -->
        <Peer Address="192.0.2.10"/>
        <Peer Address="192.0.2.11"/>
      </Peers>
      <ParticipantIndex>auto</ParticipantIndex>
      <MaxAutoParticipantIndex>23</MaxAutoParticipantIndex>
      <!-- a few seconds across a real network, to ride out short stalls -->
      <LeaseDuration>3s</LeaseDuration>
    </Discovery>
    <Internal>
      <SocketReceiveBufferSize min="default" max="32MiB"/>
    </Internal>
  </Domain>
</CycloneDDS>
