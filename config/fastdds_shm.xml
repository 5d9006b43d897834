<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for t3dp on one machine: large point clouds over shared memory, everything else over UDP
  on the loopback interface only.

    export FASTRTPS_DEFAULT_PROFILES_FILE=$PWD/config/fastdds_shm.xml   # Fast DDS 2.x (ROS 2 Jazzy)
    export FASTDDS_DEFAULT_PROFILES_FILE=$PWD/config/fastdds_shm.xml    # Fast DDS 3.x

  Why: with the default 512 KiB shared-memory segment, a 640x480 realsense cloud (4.9 MB) at 30 Hz under
  sensor-data QoS loses most messages; a 64 MiB segment delivered 150/150 at 9-16 ms mean latency
  (measured on the 2-core development machine, docs/deployment.md). useBuiltinTransports is false so that only these two transports exist: no
  traffic leaves the machine (pair with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).

  leaseAnnouncement 0.25 s (Fast DDS default: 3 s): how often a participant re-announces itself. A process that
  joins the graph (a restarted node) often waited for the others' next announcement before it matched them:
  its first message came 0.4-0.6 s or 1.9-2.7 s after rclpy.init (bimodal, 6 tries), and with 0.25 s in 8 of 8
  tries 0.41-0.66 s (docs/deployment.md, "Restarts"). The cost is one small discovery packet per participant
  every 0.25 s on the loopback interface.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>t3dp_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>t3dp_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="t3dp_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>t3dp_shm</transport_id>
        <transport_id>t3dp_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>250000000</nanosec>
          </leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
