<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile: this process talks over UDP on the loopback only, no shared memory.

  For a node that may be killed and restarted (a driver, the estimator): Fast DDS's shared memory
  can deliver nothing to, or block a writer on, a participant started after one was SIGKILLed
  (docs/safety.md). Use it with the discovery range that leaves rmw_fastrtps's transports to this
  file:

    ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT \
    FASTRTPS_DEFAULT_PROFILES_FILE=<share>/flexbase_control/config/fastdds_udp_localhost.xml \
    ros2 run flexbase_control estimator ...

  Under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, rmw_fastrtps (Jazzy) installs shared memory and
  UDP itself and neither this file's transports nor FASTDDS_BUILTIN_TRANSPORTS take effect. The
  initial peers reach the participants of the same host that listen on 127.0.0.1 (ids 0-31), as
  the LOCALHOST range does: nodes with either setting discover each other.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>udp_localhost</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
        <maxInitialPeersRange>32</maxInitialPeersRange>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="udp_localhost" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>udp_localhost</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <!-- a unicast locator of its own, so that no multicast one is made (as the LOCALHOST range does) -->
          <metatrafficUnicastLocatorList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
