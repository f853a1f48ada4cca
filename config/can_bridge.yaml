# ROS 2 parameters of the CANopen drive bridge (delta_can_bridge), e.g.
#   delta_can_bridge --ros-args --params-file config/can_bridge.yaml
# Every parameter is read-only (applied once at start). The robot numbers (encoder
# resolution, gear ratio, rated torque, peak current) come from robot.yaml, not from here;
# docs/can_bridge.md lists the drive settings to check on real hardware.
# The values below run against the simulated drives (delta_virtual_drives) on this machine;
# for a real bus set e.g. interface: socketcan, channel: can0, bus_options: [""].
delta_can_bridge:
  ros__parameters:
    interface: udp_multicast           # python-can interface: socketcan | pcan | kvaser | virtual | udp_multicast ...
    channel: "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173"  # udp_multicast IPv6 group (python-can default); can0 for socketcan [assumption]
    bitrate: 1000000                   # bit/s; 0 = keep the interface's setting (socketcan: set by `ip link`) [assumption]
    bus_options: ["port=43113"]        # extra python-can arguments, key=value (udp_multicast port: python-can default)
    node_ids: [1, 2, 3]                # CANopen node IDs of the drives of joint_1, joint_2, joint_3 [assumption]
    eds_file: ""                       # "" = config/can/delta_drive.eds (the simulated drives' dictionary)
    robot_config: ""                   # "" = config/robot.yaml
    sync_period: 0.001                 # s, SYNC = control period [paper section 4, 1 kHz]
    tpdo_timeout: 0.010                # s, trip when a drive's TPDOs are missing this long (10 SYNCs) [assumption]
    command_watchdog: 0.005            # s, trip when /effort_command is missing this long [assumption]
    enable_timeout: 2.0                # s, trip when the drives do not reach OPERATION ENABLED [assumption]
    startup_timeout: 10.0              # s, keep trying the SDO configuration while the drives boot [assumption]
    fault_reaction: quick_stop         # quick_stop (controlword 0x0002) | zero_torque (stay enabled, 0 torque)
    rpdo_transmission_type: 255        # 255 = torque applied on arrival (least delay); 1 = at the next SYNC (+1 cycle) [assumption]
    pdo_layout: full                   # full (2 TPDOs/drive, 106 % of 1 Mbit/s at 1 kHz) | compact (1 TPDO, 75 %): compact on a real bus
    sdo_timeout: 0.3                   # s, per SDO request [assumption]
    verify_drive_settings: error       # error | warn | off: check 0x6076 / 0x608F / 0x6091 against robot.yaml
    heartbeat_ms: 0                    # 0x1017 producer heartbeat to write, 0 = leave the drive's setting [assumption]
    realtime_priority: 0               # SCHED_FIFO priority of the SYNC thread (needs CAP_SYS_NICE), 0 = normal [assumption]
    compensate_gear_efficiency: false  # false = the simulator's nominal conversion tau_cmd / ratio on the motor
    max_torque_permille: -1            # clamp and 0x6072, per mille of rated motor torque; -1 = peak_current * K_t [assumption]
    velocity_units_per_count_s: 1.0    # 0x606C units per motor count/s (1.0: the drive reports counts/s) [assumption]
    position_offset: [0.0, 0.0, 0.0]   # rad, joint angle at encoder count 0 (homing) [assumption]
    direction: [1.0, 1.0, 1.0]         # +1 / -1, sign between motor and joint per axis [assumption]
    diagnostics_period: 1.0            # s [assumption]
