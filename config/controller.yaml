# ROS 2 parameters file for the controller node (ros2 run ... --ros-args --params-file).
# The same file is the default of the NumPy core (delta_control.laws.ControllerParams), so
# there is one source of truth: every law parameter must be present here. Per-joint gains
# are lists of three doubles (joint_1..3). Gains from the paper's Table 2, identical for
# TDCFOS and TDCIOS. Keys other than these belong to the node and are ignored by the core.
delta_controller:
  ros__parameters:
    law: tdcfos                           # tdcfos | tdcios | tdc
    k_d: [1800.474, 1800.474, 1800.474]   # 1/s [paper Table 2]
    k_p: [5.461, 5.461, 5.461]            # rad/s^2, switching gain [paper Table 2]
    m_bar: [0.001, 0.001, 0.001]          # kg*m^2 [paper Table 2; units assumed]
    lambda_order: 0.1                     # TDCFOS fractional order, 0 < lambda < 1 [paper Table 2]
    gl_memory: 1000                       # GL short memory N, past samples (1 s) [assumption]
    sampling_period: 0.001                # s, h = TDE delay L [paper section 4]
    # How TDCIOS and TDC form edot (eq. 7); TDCFOS always differentiates the sampled e.
    # sampled_error: backward difference of the sampled e (GL order 1), so TDCIOS is the
    #   lambda -> 0 limit of TDCFOS (the fair comparison, docs/control.md);
    # reference_velocity: analytic qd_d minus backward-difference qd (eq. 7 read literally,
    #   the first wave's results; it adds a (h/2)*qd_d position bias).
    edot_source: sampled_error            # sampled_error | reference_velocity [assumption]
    # What the TDE (eq. 5) takes as tau_{t-L}, the torque of the last period (docs/control.md):
    # applied: the torque the plant reports it delivered (/joint_states effort, the drive
    #   torque before the gear's losses, 0x6077 on a CAN drive; if a state carries none, the
    #   last command sent, or zero once command_timeout has passed: the plant's watchdog),
    #   plus the part of the law's torque that was not delivered, carried up to
    #   tde_carry * torque_limit; commands are clipped to torque_limit. A drive that clamps,
    #   or a watchdog zero, cannot run the sum away, and the law keeps its memory of the
    #   error it could not correct meanwhile.
    # commanded: the law's own last torque, unclipped (the paper's literal eq. 5).
    # Without saturation, late commands or missed samples both give the same numbers.
    tde_torque: applied                   # applied | commanded [assumption]
    tde_carry: 20.0                       # carry bound, in torque_limits [assumption]
    # torque_limit: per-joint drive torque limit, N*m; not set here: its default is
    #   robot.yaml's motor.peak_current * motor.torque_constant * gear.ratio (2.256 N*m).
    #   Set [a, b, c] here to override.
    command_timeout: 0.005                # s, = delta_simulator watchdog_timeout [assumption]
    # Conventional TDC baseline (eq. 8 corrected: u = qdd_d + k_d*edot + k_p*e). The paper
    # gives no TDC gains; Table 2's k_p is a sliding (switching) gain, so TDC has its own.
    tdc_k_d: [1800.474, 1800.474, 1800.474]  # 1/s, same as Table 2 k_d [assumption]
    tdc_k_p: [900.0, 900.0, 900.0]        # 1/s^2 [assumption]
