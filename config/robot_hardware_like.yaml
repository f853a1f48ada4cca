# The Delta robot with a hardware-like actuation (issue 15): the same robot as robot.yaml
# (geometry, masses, motor constants), plus the effects a robot of the paper's class has
# and the ideal plant lacks: a one-cycle command delay, a current loop of finite
# bandwidth, a compliant 12:1 planetary gear with backlash (encoder on the motor side),
# Stribeck friction, torque ripple and encoder noise. Every number the paper does not give
# is tagged [assumption] with the catalogue class it is taken from; docs/plant.md,
# "Actuation effects", describes the models. Select it with
# `delta_experiment --robot-config config/robot_hardware_like.yaml` or the nodes'
# `robot_config` parameter.
geometry:
  base_radius: 0.100          # m, shoulder joint axis to base centre [assumption]
  plate_radius: 0.050         # m, forearm attachment to plate centre [assumption]
  upper_arm: 0.380            # m [paper Table 1, L_a]
  forearm: 0.205              # m [paper Table 1, L_b]
  parallelogram_width: 0.040  # m, spacing of the two forearm rods [assumption]
  arm_angles_deg: [0.0, 120.0, 240.0]  # deg, azimuth of arm i about the base z axis [assumption]
  # The paper's path points are given in a task frame whose origin lies this far below
  # the base plane (z = 0 cannot be the base plane: READING-NOTES.md).
  task_frame_z: -0.440        # m [assumption]

masses:
  plate: 0.042                # kg [paper Table 1, m_n]
  upper_arm: 0.098            # kg per arm [paper Table 1, m_br]
  forearm: 0.028              # kg per forearm (both rods together) [paper Table 1, m_ab]
  elbow: 0.015                # kg per elbow [paper Table 1, m_c]

motor:                        # small brushed DC motor (Maxon RE 25 class) [assumption]
  torque_constant: 0.0235     # N*m/A [assumption]
  resistance: 2.32            # ohm, winding [assumption]
  inductance: 0.00024         # H, neglected at 1 kHz (electrical tau ~0.1 ms) [assumption]
  rotor_inertia: 1.08e-6      # kg*m^2 [assumption]
  supply_voltage: 24.0        # V, drive bus voltage [assumption]
  rated_torque: 0.0288        # N*m continuous, motor side [assumption]
  peak_current: 8.0           # A, drive peak current limit (about 1.9 N*m at the joint) [assumption]
  # Actuation effects (docs/plant.md, "Actuation effects"); these defaults are the ideal drive.
  current_loop_bandwidth_hz: 1000.0  # Hz, first-order current loop [assumption: drive of the maxon EPOS4 class, PI current loop sampled at 25 kHz (data sheet), closed-loop bandwidth ~1 kHz]
  torque_ripple: 0.03         # fraction of the motor torque [assumption: ironless brushed DC (RE class), commutation ripple of a few percent]
  ripple_periods_per_rev: 10  # ripple periods per motor turn [assumption: 5 commutator segments, 2 ripple periods per segment]

gear:
  ratio: 12.0                 # joint turns 1 per 12 motor turns [paper section 4]
  efficiency: 0.85            # planetary gearbox [assumption]
  gear_inertia: 0.5e-7        # kg*m^2, motor side [assumption]
  stiffness: 1000.0           # N*m/rad at the joint [assumption: 22-32 mm planetary gearhead class; a 40 mm precision planetary lists ~1 N*m/arcmin = 3400 N*m/rad, scaled by size]
  damping: 0.3                # N*m*s/rad at the joint [assumption: ~4 % damping ratio of the arm mode on the gear]
  backlash_deg: 0.5           # deg at the joint, total play [assumption: standard 22-32 mm planetary gearheads, 0.5-1 deg average no-load backlash; low-backlash versions 0.15-0.5 deg]

friction:                     # joint side
  coulomb: 0.05               # N*m [assumption]
  viscous: 0.01               # N*m*s/rad [assumption]
  smoothing_velocity: 0.005   # rad/s, tanh smoothing of the Coulomb term [assumption]
  static: 0.075               # N*m, breakaway torque [assumption: 1.5 x Coulomb, greased gear train and bearings]
  stribeck_velocity: 0.02     # rad/s at the joint [assumption: Stribeck velocity of lubricated gear contacts, 0.01-0.1 rad/s]

encoder:
  counts_per_rev: 4096        # motor-shaft counts per turn (1024 lines, quadrature) [assumption]
  noise_std_counts: 0.5       # counts RMS before rounding [assumption: edge jitter of a 1024-line quadrature encoder on a vibrating shaft]
  delay_steps: 0              # steps [assumption: the drive latches the count at SYNC and sends it in that cycle's TPDO]

joint_limits:
  lower: 0.60                 # rad, upper arm angle below the horizontal [assumption]
  upper: 1.90                 # rad [assumption]
  max_velocity: 30.0          # rad/s, beyond this the plant goes to its safe state [assumption]

sampling_period: 0.001        # s [paper section 4, 1 kHz]
gravity: 9.81                 # m/s^2 [assumption]

# ---- PyBullet plant (delta_sim) ---------------------------------------------------------
links:                        # shapes that set the link inertias (masses above)
  upper_arm_tube_radius: 0.008  # m, thin-walled carbon tube, axial inertia m r^2 [assumption]
  forearm_rod_radius: 0.003     # m, forearm rods, spin inertia m r^2 / 2 [assumption]
  plate_disc_radius: 0.060      # m, plate as a uniform disc (orientation locked) [assumption]

simulation:                   # PyBullet settings of delta_sim (docs/plant.md says why)
  solver_iterations: 100      # numSolverIterations cap of the multibody constraint solver [assumption]
  solver_residual_threshold: 1.0e-12  # PGS stops below this residual (PyBullet default 1e-7 stops early) [assumption]
  erp: 0.8                    # Baumgarte factor of the loop-closure constraints [assumption]
  constraint_max_force: 1.0e4 # N, cap of each point-to-point closure impulse / h [assumption]
  massless_link_mass: 1.0e-5  # kg, U-joint cross and plate sliders [assumption]
  max_joint_velocity: 1000.0  # rad/s or m/s, PyBullet's internal clamp, kept out of the way [assumption]
  closure_fault_tolerance: 0.002  # m, |E_i P_i| - L_b beyond this is reported as a fault [assumption]
  substeps: 4                 # physics steps per 1 ms control step [assumption: resolves the 47 Hz arm mode on the gear and the backlash contacts]

actuation:
  command_delay_steps: 1      # steps [assumption: CiA 402 drive latching the RPDO at the next SYNC, one cycle]

# Default disturbances: none. A run may pass its own (same keys) to DeltaPlant.
disturbances:
  payload_mass: 0.0           # kg carried by the plate [assumption]
  payload_time: 0.0           # s, time the payload is picked up [assumption]
  force:                      # external force on the plate, task-frame axes
    kind: none                # none | step | sine [assumption]
    start_time: 0.0           # s [assumption]
    end_time: null            # s, null = until the end [assumption]
    vector: [0.0, 0.0, 0.0]   # N, force (sine: amplitude) [assumption]
    frequency: 0.0            # Hz, sine only [assumption]
