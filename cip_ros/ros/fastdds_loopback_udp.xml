<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS participant profile of a cip_ros process run with
  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (see cip_ros/nodes/transport.py).

  What rmw_fastrtps sets up for LOCALHOST, less its shared-memory transport: no
  multicast, discovery by unicast to 127.0.0.1 (32 participants' ports, as rmw_fastrtps
  uses). In addition, the UDP transport is bound to the loopback interface (rmw_fastrtps's
  listens on every interface), so nothing of it leaves the host. Peers that do use
  shared memory talk to this process over UDP.
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>cip_ros_loopback_udp</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
        <maxInitialPeersRange>32</maxInitialPeersRange>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="cip_ros_loopback_udp" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>cip_ros_loopback_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator>
              <udpv4/>
            </locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
