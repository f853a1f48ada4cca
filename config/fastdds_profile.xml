<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile of the node graph: larger shared-memory buffers, for lossless 1 kHz
  traffic on an overloaded machine (measured in docs/rosbags.md, "Loss under overload"),
  and dead readers dropped fast. Used by the experiment runner, the benchmarks and the
  node tests (FASTRTPS_DEFAULT_PROFILES_FILE=<this file> for every node); opt-in for nodes
  started by hand. Installed as share/delta_tdcfos/config/fastdds_profile.xml.

  segment_size 16 MiB (default 512 kB): shared-memory segment per participant. With the
    defaults a subscriber that gets no CPU for ~100 ms while ~7000 messages/s arrive loses
    a block of messages (the publisher's segment runs out of buffers, and a reliable
    keep-last writer cannot repair the gap).
  port_queue_capacity 16384 (default 512): descriptors a listening port can queue.
  healthy_check_timeout_ms 250 (default 1000): the shared-memory port watchdog. Every
    process with a port open checks it at most every this long (and every 1 s at most): a
    listener thread that waits for data must wake every third of it (its
    port_wait_timeout) to show it is alive; one whose sign of life did not change between
    two checks is taken for dead and its port is marked broken. A dead reader (SIGKILL) is
    so found within ~1-2 s. It was 10 ms (every listener to wake every 3 ms, and a
    listener held off ~10 ms, e.g. the SCHED_FIFO-1 visualiser or the runner's own node
    behind the SCHED_FIFO loop on a busy machine, was taken for dead: that node then got
    nothing more, no sample, no service request; 2 of 34 main jobs at load 4-8, and 2 of
    6 with the visualiser's threads moved to the runner node's priority). The 10 ms came
    from a killed controller with the default 1000 (the realtime simulator at 0.2x real
    time, test_faults_realtime).
  leaseDuration 5 s, announced every 1 s (default 20 s): a killed node's readers are
    dropped after this, so its writers stop sending to them.
  heartbeatPeriod 50 ms (default 3 s): a reliable writer's periodic HEARTBEAT, which its
    readers answer with the ACKNACK that acknowledges what they got. A node that waits
    before exiting or ending an episode until its readers acknowledged the last samples
    (wait_for_all_acked: the simulator at each episode's end) otherwise waited up to 3 s
    for the next heartbeat (1.9-2.7 s per episode of the main job, measured).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>delta_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
      <port_queue_capacity>16384</port_queue_capacity>
      <healthy_check_timeout_ms>250</healthy_check_timeout_ms>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>delta_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="delta_large_shm" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>5</sec></leaseDuration>
          <leaseAnnouncement><sec>1</sec></leaseAnnouncement>
        </discovery_config>
      </builtin>
      <userTransports>
        <transport_id>delta_shm</transport_id>
        <transport_id>delta_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
  <data_writer profile_name="delta_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
