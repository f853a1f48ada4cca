# ROS 2 parameters of the CANopen drive bridge (delta_can_bridge) with the SIMULATED drives
# (delta_virtual_drives) on this machine. The one source of the bridge's defaults: the node
# declares every parameter with the value below (delta_can.config.BridgeConfig, whose fields
# carry the descriptions and ranges); a key missing here is an error.
#   delta_can_bridge                                     # these defaults
#   delta_can_bridge --ros-args -p "bus_options:=[port=43120]"
# For three real drives on SocketCAN use config/can_bridge_hardware.yaml instead:
#   delta_can_bridge --ros-args --params-file config/can_bridge_hardware.yaml
# Every parameter is read-only (applied once at start). The robot numbers (encoder
# resolution, gear ratio, rated torque, peak current, joint limits) come from robot.yaml.
delta_can_bridge:
  ros__parameters:
    # -- bus
    interface: udp_multicast           # python-can interface: socketcan | pcan | kvaser | virtual | udp_multicast ...
    channel: "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173"  # udp_multicast IPv6 group (python-can default)
    bitrate: 1000000                   # bit/s; 0 = keep the interface's setting
    bus_options: ["port=43113"]        # extra python-can arguments, key=value (udp_multicast port: python-can default)
    node_ids: [1, 2, 3]                # CANopen node IDs of the drives of joint_1, joint_2, joint_3
    eds_file: ""                       # "" = config/can/delta_drive.eds (the simulated drives' dictionary)
    robot_config: ""                   # "" = config/robot.yaml
    # -- SYNC and timing (docs/can_bridge.md, "Timing")
    sync_source: bridge_thread         # bridge_thread | kernel (python-can send_periodic) | drive (a drive produces SYNC, 0x1005)
    sync_producer_node: 0              # sync_source drive: the producing node, 0 = the first of node_ids
    sync_period: 0.001                 # s, SYNC = control period [paper section 4, 1 kHz]
    sync_pacing: wall_clock            # wall_clock | command (virtual_drives only: SYNC waits for the answer or the TPDOs, lockstep over CAN)
    pacing_timeout: 0.1                # s, sync_pacing command: longest wait for the answer or the TPDOs [assumption]
    tpdo_timeout: 0.010                # s, trip when a drive's TPDOs are missing this long (10 SYNCs) [assumption]
    command_watchdog: 0.005            # s, trip when /effort_command is missing this long [assumption]
    stall_timeout: 0.5                 # s, trip when no cycle ran this long on the wall clock (this shared VM stalls for 0.1-1.5 s under load) [assumption]
    enable_timeout: 2.0                # s, trip when the drives do not reach OPERATION ENABLED [assumption]
    startup_timeout: 10.0              # s, keep trying the SDO configuration while the drives boot [assumption]
    rpdo_transmission_type: 255        # 255 = torque applied on arrival (least delay); 1 = at the next SYNC (+1 cycle) [assumption]
    pdo_layout: full                   # full (2 TPDOs/drive, 106 % of 1 Mbit/s at 1 kHz: software buses only) | compact (75 %)
    sdo_timeout: 0.3                   # s, per SDO request [assumption]
    realtime_priority: 0               # SCHED_FIFO priority of the node process (every thread; needs CAP_SYS_NICE), 0 = normal [assumption]
    # -- drive checks at start
    verify_drive_settings: error       # error | warn | off: check 0x6076 / 0x608F / 0x6091 against robot.yaml
    vendor_id: 0                       # 0x1018:1 of the simulated drives (EDS VendorNumber); -1 = not checked
    product_code: 1026                 # 0x1018:2 = 0x402 of the simulated drives; -1 = not checked
    # -- fail-safes and stopping (docs/can_bridge.md, "Fail-safe chain")
    master_node_id: 127                # the bridge's heartbeat COB-ID 0x77F [assumption]
    heartbeat_period: 0.01             # s, the bridge's heartbeat, sent by its cycle [assumption]
    consumer_heartbeat_time: 1.0       # s, 0x1016 on every drive: heartbeat missing this long -> EMCY 0x8130 + 0x6007 (above stall_timeout: this VM stalls) [assumption]
    abort_connection_option: 3         # 0x6007 on every drive: 3 = quick stop on heartbeat loss
    drive_heartbeat_period: 0.0        # s, 0x1017 of the drives, 0 = leave [assumption]
    stop_reaction: quick_stop          # quick_stop (the arms fall) | hold (the bridge's PD holds the pose; watchdog/stall trips)
    stop_confirm_timeout: 0.5          # s, wait this long for every statusword to confirm the stop [assumption]
    hold_stiffness: 20.0               # N*m/rad, PD of hold / soft start (stable up to ~20 ms of delay on the independent-joint arm) [assumption]
    hold_damping: 0.6                  # N*m*s/rad [assumption]
    hold_integral: 100.0               # N*m/(rad*s), removes the gravity offset of the PD [assumption]
    # -- torque and units
    compensate_gear_efficiency: false  # false = the simulator's nominal conversion tau_cmd / ratio on the motor
    max_torque_permille: -1            # clamp and 0x6072, per mille of 0x6076; -1 = peak_current * K_t (6527 = 6.5x rated) [assumption]
    i2t_limit_permille: 0              # rms limit (0 = off: the simulated drives do not heat up) [assumption]
    i2t_time_constant: 12.0            # s, thermal time constant of the winding [assumption]
    velocity_units_per_count_s: 1.0    # 0x606C units per motor count/s (1.0: the drive reports counts/s)
    position_offset: [0.0, 0.0, 0.0]   # rad, joint angle at encoder count 0 (homing, docs)
    direction: [1.0, 1.0, 1.0]         # +1 / -1, sign between motor and joint per axis (bring-up, docs)
    joint_limit_margin: 0.05           # rad beyond robot.yaml joint_limits -> trip [assumption]
    velocity_limit: -1.0               # rad/s -> trip; -1 = robot.yaml joint_limits.max_velocity
    # -- start
    soft_start: false                  # true: move to the path start with the PD before publishing states (hardware file: true); off here, today's behaviour: over udp_multicast on this loaded VM the PD's loop is too late to hold (docs)
    soft_start_speed: 0.5              # rad/s, largest joint speed of the ramp [assumption]
    soft_start_to_path_start: true     # the goal is the trajectory's first point (IK of the path start)
    soft_start_target: [1.2, 1.2, 1.2] # rad, the goal when soft_start_to_path_start is false
    soft_start_tolerance: 0.01         # rad [assumption]
    bringup: false                     # true: the bring-up procedure (docs), then exit
    bringup_torque: 0.6                # N*m at the joint, above the arm's gravity moment (~0.34 N*m) [assumption]
    bringup_speed: 0.3                 # rad/s, lift and lowering speed [assumption]
    bringup_timeout: 10.0              # s per bring-up phase [assumption]
    # -- simulated drives hosted in this process (tests and demos only)
    virtual_drives: false              # true: drives in this process on the python-can virtual bus (interface virtual)
    virtual_plant: pybullet            # independent | pybullet
    virtual_q0_path_start: true        # the hosted drives start at the path start
    virtual_q0: [1.2, 1.2, 1.2]        # rad, their start when virtual_q0_path_start is false
    expected_subscribers: 0            # /joint_states readers (+ an /effort_command publisher) to wait for before the first SYNC; 0 = start at once
    diagnostics_period: 1.0            # s
