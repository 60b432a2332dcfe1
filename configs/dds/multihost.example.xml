<?xml version="1.0" encoding="UTF-8"?>
<!--
  EXAMPLE ONLY: a hand-written Cyclone config for a run across hosts. Not used by default.

  Most runs across hosts need no XML at all: give `covar train` the listen option with the
  interface, and `covar worker` the join option with a copy of RUN/join.json on the other hosts;
  covar makes the DDS config itself (docs/multihost.md has the commands: an XML comment cannot
  hold a double dash).

  This file is for what that does not cover (several interfaces, fixed peers, other Cyclone
  settings). Copy it, edit the three marked places, and give it to every process of the run:
      coordinator: [dds] config = "/path/multihost.xml" and interfaces = ["eth0"] in the run
                   config (covar refuses a config that sends on interfaces the run does not name)
      workers:     `covar worker` with the join option (a copy of join.json) and the dds-config
                   option (/path/multihost.xml)

  1. NetworkInterface: the interface (name or address) that faces the other hosts.
  2. Peers: every host of the run, by address. Unicast discovery only; no multicast.
  3. MaxMessageSize/FragmentSize: fragments must fit the link's MTU. The values here are
     Cyclone's own defaults for Ethernet (1344-byte fragments; datagrams of several fragments).

  Every message is sealed with keys from the run secret (docs/protocol.md, "Sealing"). Open UDP
  ports 7410 + 250*domain up to + 2*23 + 1 on the firewall, for the run's domain (in join.json).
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
