<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile with 32 MiB shared-memory segments (the default is 512 KiB, smaller than one 1.5-2 MB cloud).
  With the default segment a large message is fragmented and a best-effort reader loses most of them (measured:
  docs/BENCHMARKS.md, "ROS transport: QoS delivery of large clouds"). The segment that matters is the PUBLISHER's:
  load this profile in the process of a best-effort cloud driver (and of `replay`, which loads it by itself unless
  the variable is set):
      export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix biloc_ros)/share/biloc_ros/config/fastdds_shm.xml
  UDPv4 stays available (all interfaces) so that processes on other machines, or ones without this profile, still
  match.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>biloc_shm_big</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>biloc_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="biloc_large_shm" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>biloc_shm_big</transport_id>
        <transport_id>biloc_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
