# The paper's pick-and-place path (section 4) in the task frame of robot.yaml
# (task_frame_z below the base). Tagged like robot.yaml.
path:
  point_a: [0.03, 0.05, 0.0]     # m [paper section 4, point (a)]
  point_b: [0.03, -0.15, 0.0]    # m [paper section 4, point (b)]
  # The paper prints z = -0.41 m, unreachable with Table 1's arms (READING-NOTES.md);
  # -0.041 m is the probable value.
  point_c: [0.1, 0.1, -0.041]    # m [assumption, paper prints -0.41]
  transit_height: 0.038          # m, height of the semi-ellipsoid arc [paper section 4]
  sequence: [a, b, a, c, a]      # [paper section 4]
  dwell: 0.2                     # s, rest at each waypoint [assumption]
  initial_rest: 0.2              # s, rest at (a) before the first move [assumption]
  final_rest: 0.0                # s, rest at the last waypoint inside the trajectory [assumption]
  # Rest-to-rest law along each arc: cycloidal | quintic | septic (docs/trajectory.md);
  # each move's duration is set so that its peak Cartesian acceleration is the limit.
  time_law: cycloidal            # [assumption, the paper gives no time law]
  cycles: 1                      # repetitions of the sequence [assumption]

# Each scenario may override any key of `path` (e.g. cycles, dwell, time_law).
scenarios:
  scenario1:
    peak_acceleration: 10.0      # m/s^2 [paper section 4.1]
  scenario2:
    peak_acceleration: 15.0      # m/s^2 [paper section 4.1 (second), scenario 2]
