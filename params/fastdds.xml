<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for hessianforge_ros: everything stays on this host.
  * Shared memory carries the large PointCloud2 / MarkerArray messages between local processes; the
    segment holds several 2 MB clouds at once (the built-in 512 KiB segment drops most of them).
  * UDP is only on the loopback interface (discovery and any fallback traffic never leave the machine).
  Used through FASTRTPS_DEFAULT_PROFILES_FILE (the Makefile and tests set it).
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>hessianforge_shm</transport_id>
        <type>SHM</type>
        <segment_size>33554432</segment_size>
        <port_queue_capacity>512</port_queue_capacity>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>hessianforge_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="hessianforge_local" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>hessianforge_shm</transport_id>
          <transport_id>hessianforge_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
