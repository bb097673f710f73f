<?xml version="1.0" encoding="UTF-8" ?>
<!--
  openpano_ros: Fast DDS participant profile for large images (4 x 1088x1280 rgb8 = 4 x 4.2 MB at 20 Hz).

  Fast DDS's default shared-memory segment (512 KB) cannot hold one 4 MB image, and 50-75 % of
  the frames are lost between two processes (best-effort and reliable alike). This profile
  replaces the builtin transports with a SHM transport with a 128 MB segment (same host) and
  UDPv4 (discovery and other hosts). It matters on the PUBLISHING side: camera drivers should use
  it too. The openpano_ros nodes load it unless FASTRTPS_DEFAULT_PROFILES_FILE (or
  FASTDDS_DEFAULT_PROFILES_FILE) is already set:

    export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix openpano_ros)/share/openpano_ros/config/fastdds_large_shm.xml
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>openpano_shm_large</transport_id>
      <type>SHM</type>
      <segment_size>134217728</segment_size>
      <port_queue_capacity>4096</port_queue_capacity>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>openpano_udpv4</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="openpano_large_shm" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>openpano_shm_large</transport_id>
        <transport_id>openpano_udpv4</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
