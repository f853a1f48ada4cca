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
  healthy_check_timeout_ms 10 (default 1000): the shared-memory port watchdog. Every
    process with a port open checks it at most every this long (and every 1 s at most): a
    listener thread that waits for data must wake every third of it to show it is alive;
    one whose sign of life did not change between two checks is taken for dead and its
    port is marked broken. 10 ms finds a SIGKILLed reader at once, so the writers stop
    sending to it: with the default 1000 the realtime simulator fell to 0.2x real time
    after a controller was killed (test_faults_realtime). The price: a listener held off
    its CPU ~10 ms (the SCHED_FIFO-1 visualiser or the runner's own node behind the loop on
    a busy machine) is taken for dead too and gets nothing more (the deaf visualiser: 2 of
    34 main jobs beside two busy loops, docs/benchmarks.md). 250 ms cured that (0 of 41
    runs) but was reverted the same day: after a SIGKILL the trajectory's writer stalled
    on the dead port long enough to fall behind the states for good, and the restarted
    controller got no reference (2 of 5 runs of test_faults_realtime). The trade-off is open.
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
      <healthy_check_timeout_ms>10</healthy_check_timeout_ms>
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
