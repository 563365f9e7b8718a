<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for FLAME fleets (./flame sets FASTRTPS_DEFAULT_PROFILES_FILE to this file
  unless you set your own). Model weights are tens of MB a message: a shared-memory segment
  that holds a whole message avoids fragmenting it (measured ~1.6x faster round trips on one
  host), and UDPv4 with large socket buffers still reaches robots on other hosts.

  Reliable writers announce unacknowledged samples every 100 ms instead of Fast DDS's 3 s, so a
  sample that did not get through the first time is sent again within 100 ms. The transport
  benchmark lost some (small goals to a robot that had just exchanged tens of MB), and each loss
  stalled its round for 3 s. On a link slower than a model per period (a model of 35 MB takes
  0.3 s at 1 Gbit/s), a reader may ask again for a sample still in flight: raise the period there.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>flame_shm</transport_id>
      <type>SHM</type>
      <segment_size>268435456</segment_size>
      <maxMessageSize>268435456</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>flame_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>33554432</sendBufferSize>
      <receiveBufferSize>33554432</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="flame_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>flame_shm</transport_id>
        <transport_id>flame_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
  <data_writer profile_name="flame_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
