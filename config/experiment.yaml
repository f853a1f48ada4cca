# Settings of the experiment's statistics and matched-effort study (delta_experiment).
# Tagged like robot.yaml: none of these numbers is in the paper.
statistics:
  # Seeded headless repeats of every (law, scenario): each seed draws encoder noise and a
  # random initial offset of the robot from the path's start (docs/control.md, "Statistics").
  seeds: 10                      # repeats per (law, scenario) [assumption]
  first_seed: 0                  # seeds are first_seed .. first_seed + seeds - 1 [assumption]
  noise_std_counts: 0.25         # Gaussian encoder noise before rounding, counts [assumption]
  initial_offset_std: 5.0e-5     # rad per joint, about 0.4 encoder counts (below the tracking MAE) [assumption]
  bootstrap_resamples: 10000     # resamples of the seeds for each interval [assumption]
  confidence: 0.95               # level of the bootstrap percentile intervals [assumption]
  workers: 2                     # processes that run the seeds (0 = one per core) [assumption]

effort:
  # Matched-effort study (docs/control.md, "Matched effort"): sweep one gain per law and
  # set RMSE norm against the torque's total variation.
  k_d: [300.0, 600.0, 1000.0, 1400.0, 1800.474, 2500.0, 3500.0, 5000.0, 7000.0, 10000.0]  # 1/s (TDCFOS: s^(lambda-1)) [assumption]
  lambda_order: [0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4]  # TDCFOS only [assumption]
  seeds: 5                       # seeds per point of the sweep [assumption]
  match_tolerance: 0.05          # relative total-variation match of the matched-effort row [assumption]
