"""A Fast DDS XML profile with larger shared-memory buffers, for lossless 1 kHz traffic
on an overloaded machine (measured in docs/rosbags.md, "Loss under overload").

With Fast DDS's defaults (512 kB shared-memory segment per participant, 512-descriptor
port queues), a subscriber process that gets no CPU for ~100 ms while ~7000 messages/s
arrive loses a block of messages: the publisher's segment runs out of buffers, and a
reliable writer with the graph's keep-last-10 history cannot repair the gap. Giving
every process of the graph this profile (``FASTRTPS_DEFAULT_PROFILES_FILE``) removes that
failure mode. It is opt-in: nodes work without it. No rclpy import here.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Shared-memory segment per participant, bytes (default 512 kB).
SEGMENT_SIZE = 16 * 1024 * 1024
#: Descriptors a listening port can queue (default 512).
PORT_QUEUE_CAPACITY = 16384
#: How long a writer waits for a full port's listener to show it is alive, ms (default
#: 1000). A port stays full when its reader's process died (SIGKILL): with the default,
#: every write to that reader stalled the writer, and the realtime simulator fell to 0.2x
#: real time after its controller was killed (test_faults_realtime).
HEALTHY_CHECK_TIMEOUT_MS = 10
#: Participant lease, s (Fast DDS default 20): a killed node's readers are dropped after
#: this, so its writers stop sending to them; announced every LEASE_ANNOUNCEMENT_S.
LEASE_DURATION_S = 5
LEASE_ANNOUNCEMENT_S = 1

PROFILE_XML = f"""<?xml version="1.0" encoding="UTF-8"?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>delta_shm</transport_id>
      <type>SHM</type>
      <segment_size>{SEGMENT_SIZE}</segment_size>
      <port_queue_capacity>{PORT_QUEUE_CAPACITY}</port_queue_capacity>
      <healthy_check_timeout_ms>{HEALTHY_CHECK_TIMEOUT_MS}</healthy_check_timeout_ms>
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
          <leaseDuration><sec>{LEASE_DURATION_S}</sec></leaseDuration>
          <leaseAnnouncement><sec>{LEASE_ANNOUNCEMENT_S}</sec></leaseAnnouncement>
        </discovery_config>
      </builtin>
      <userTransports>
        <transport_id>delta_shm</transport_id>
        <transport_id>delta_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
"""

ENV_VAR = "FASTRTPS_DEFAULT_PROFILES_FILE"


def write_profile(path: str | os.PathLike[str]) -> Path:
    """Write :data:`PROFILE_XML` to ``path`` (then point ``FASTRTPS_DEFAULT_PROFILES_FILE``
    at it in the environment of every node)."""
    path = Path(path)
    path.write_text(PROFILE_XML, encoding="utf-8")
    return path


if __name__ == "__main__":  # python -m delta_bag.fastdds > profile.xml
    print(PROFILE_XML, end="")
