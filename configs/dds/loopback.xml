<?xml version="1.0" encoding="UTF-8"?>
<!--
  covar's default Cyclone DDS configuration: loopback only.

  Applied by comm/ through dds_create_domain(domain_id, xml), so CYCLONEDDS_URI cannot widen it.
  Domain Id="any": covar picks the domain id itself, derived from the run id (docs/protocol.md).
  comm/ replaces the LeaseDuration text when CommConfig::lease_ms is set.

  - Sending is confined to `lo`, multicast is off, discovery is unicast to 127.0.0.1.
    (Receive sockets are bound to 0.0.0.0 whatever the config: comm/ checks everything that arrives.)
  - 64 KB datagrams and fragments: right for loopback (MTU 65536), wrong for a real NIC
    (see multihost.example.xml).
  - ParticipantIndex auto, at most MaxAutoParticipantIndex+1 = 24 processes per domain per host:
    a run of ~10 processes, with room for a second run whose run id hashes to the same domain.
    Ports used: 7410/7411 + 250*domain + 2*index, domain 1..100, so all below 32768 (ephemeral).
  - LeaseDuration 1s: a SIGKILLed process is noticed in about 1 s (measured 0.9 s, no false
    alarms under full CPU load).
-->
<CycloneDDS xmlns="https://cdds.io/config">
  <Domain Id="any">
    <General>
      <Interfaces>
        <NetworkInterface name="lo" multicast="false"/>
      </Interfaces>
      <AllowMulticast>false</AllowMulticast>
      <MaxMessageSize>65500B</MaxMessageSize>
      <FragmentSize>60000B</FragmentSize>
    </General>
    <Discovery>
      <Peers>
        <Peer Address="127.0.0.1"/>
      </Peers>
      <ParticipantIndex>auto</ParticipantIndex>
      <MaxAutoParticipantIndex>23</MaxAutoParticipantIndex>
      <LeaseDuration>1s</LeaseDuration>
    </Discovery>
    <Internal>
      <SocketReceiveBufferSize min="default" max="32MiB"/>
    </Internal>
  </Domain>
</CycloneDDS>
