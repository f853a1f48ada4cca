# ROS 2 parameters of the CANopen drive bridge (delta_can_bridge) for THREE REAL CiA 402
# DRIVES on SocketCAN (EPOS4-, Elmo- or Copley-class over a PEAK / Kvaser adapter):
#   sudo ip link set can0 type can bitrate 1000000 restart-ms 0 && sudo ip link set can0 txqueuelen 16 up
#   delta_can_bridge --ros-args --params-file config/can_bridge_hardware.yaml -p eds_file:=/path/to/vendor.eds
# The same parameters as config/can_bridge.yaml (the simulated drives' defaults; every key
# must be in both files); what differs is commented "hardware:". Before the first run:
# docs/can_bridge.md, "Bring-up" (direction, counts per radian, homing offset) and "Drive
# settings to check". Values marked [fill in] depend on your drives.
delta_can_bridge:
  ros__parameters:
    # -- bus
    interface: socketcan               # hardware: the kernel's CAN stack (PEAK, Kvaser, ... USB adapters)
    channel: can0                      # hardware: the SocketCAN interface
    bitrate: 0                         # hardware: 0 = set by `ip link` (1 Mbit/s assumed by the bus load)
    bus_options: [""]                  # hardware: none
    node_ids: [1, 2, 3]                # [fill in] the drives of joint_1, joint_2, joint_3
    eds_file: ""                       # [fill in] the drive vendor's EDS ("" = the simulated drive's, for a dry run)
    robot_config: ""                   # "" = config/robot.yaml
    # -- SYNC and timing (docs/can_bridge.md, "Timing")
    sync_source: kernel                # hardware: SYNC from the kernel's broadcast manager (send_periodic), the bridge reacts
    sync_producer_node: 0              # sync_source drive: the producing node, 0 = the first of node_ids
    sync_period: 0.001                 # s, SYNC = control period [paper section 4, 1 kHz]
    sync_pacing: wall_clock            # wall_clock | command (virtual_drives only: SYNC waits for the answer or the TPDOs, lockstep over CAN)
    pacing_timeout: 0.1                # s, sync_pacing command: longest wait for the answer or the TPDOs [assumption]
    tpdo_timeout: 0.005                # s, hardware: 5 SYNCs without a drive's TPDO trip
    command_watchdog: 0.005            # s, trip when /effort_command is missing this long [assumption]
    stall_timeout: 0.01                # s, hardware: 10 ms without a cycle trip (a PREEMPT_RT host stays far below)
    enable_timeout: 2.0                # s, trip when the drives do not reach OPERATION ENABLED [assumption]
    startup_timeout: 30.0              # s, hardware: drives may take a while to boot
    rpdo_transmission_type: 255        # 255 = torque applied on arrival (least delay); 1 = at the next SYNC (+1 cycle) [assumption]
    pdo_layout: compact                # hardware: 75 % of 1 Mbit/s at 1 kHz (full needs 106 %)
    sdo_timeout: 0.3                   # s, per SDO request [assumption]
    realtime_priority: 80              # hardware: SCHED_FIFO for the SYNC/cycle thread (needs CAP_SYS_NICE)
    # -- drive checks at start
    verify_drive_settings: error       # error | warn | off: check 0x6076 / 0x608F / 0x6091 against robot.yaml
    vendor_id: -1                      # [fill in] 0x1018:1 of your drives (e.g. 0x000000FB Maxon); -1 = not checked
    product_code: -1                   # [fill in] 0x1018:2 of your drives; -1 = not checked
    # -- fail-safes and stopping (docs/can_bridge.md, "Fail-safe chain")
    master_node_id: 127                # the bridge's heartbeat COB-ID 0x77F [assumption]
    heartbeat_period: 0.01             # s, the bridge's heartbeat, sent by its cycle [assumption]
    consumer_heartbeat_time: 0.05      # s, hardware: a dead bridge stops the drives within 50 ms (EMCY 0x8130, 0x6007)
    abort_connection_option: 3         # 0x6007 on every drive: 3 = quick stop on heartbeat loss
    drive_heartbeat_period: 0.1        # s, hardware: 0x1017 of the drives (for a bus monitor; the bridge watches TPDOs)
    stop_reaction: quick_stop          # quick_stop (the arms fall) | hold (the bridge's PD holds the pose; watchdog/stall trips)
    stop_confirm_timeout: 0.2          # s, hardware
    hold_stiffness: 20.0               # N*m/rad, PD of hold / soft start (stable up to ~20 ms of delay on the independent-joint arm) [assumption]
    hold_damping: 0.6                  # N*m*s/rad [assumption]
    hold_integral: 100.0               # N*m/(rad*s), removes the gravity offset of the PD [assumption]
    # -- torque and units
    compensate_gear_efficiency: false  # false = the simulator's nominal conversion tau_cmd / ratio on the motor
    max_torque_permille: -1            # clamp and 0x6072, per mille of 0x6076; -1 = peak_current * K_t (6527 = 6.5x rated) [assumption]
    i2t_limit_permille: 1000           # hardware: rms limit = rated torque (0x6076); the clamp stays at the peak
    i2t_time_constant: 12.0            # s, thermal time constant of the winding [assumption]
    velocity_units_per_count_s: 1.0    # 0x606C units per motor count/s (1.0: the drive reports counts/s)
    position_offset: [0.0, 0.0, 0.0]   # rad, joint angle at encoder count 0 (homing, docs)
    direction: [1.0, 1.0, 1.0]         # +1 / -1, sign between motor and joint per axis (bring-up, docs)
    joint_limit_margin: 0.05           # rad beyond robot.yaml joint_limits -> trip [assumption]
    velocity_limit: -1.0               # rad/s -> trip; -1 = robot.yaml joint_limits.max_velocity
    # -- start
    soft_start: true                   # hardware: move to the path start with the PD before publishing states
    soft_start_speed: 0.3              # rad/s, hardware: slow first moves [assumption]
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
