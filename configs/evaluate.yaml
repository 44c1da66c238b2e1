# vbm evaluate — defaults. Every option of `vbm evaluate` overrides the matching key here.

association:
  # Largest time difference (s) between an estimate pose and its ground-truth partner.
  # evo's default (evo_ape --t_max_diff 0.01), so the same command gives the same number as
  # evo_ape; frames of one video share their timestamps with markers.csv, so 0.01 s loses none.
  t_max_diff: 0.01
  # Seconds added to the estimate's timestamps before matching (evo's --t_offset).
  t_offset: 0.0

alignment:
  # sim3 (rotation, translation, scale: the seed paper's seven parameters, evo -as),
  # se3 (rigid, evo -a), scale (scale only, evo -s), none; sim3_view: sim3 on the camera centres
  # and the points they view at the run's viewing distance (the frame to place a map in).
  method: sim3
  # Fit on the first N matched poses only (null = all). The seed fitted on ~150 of ~1000 frames.
  frames: null
  # Fit on matched poses with estimate time in [t0, t1] s only (null = all), e.g. [0.0, 5.0].
  time_window: null

rpe:
  # evo-style relative error over fixed frame steps (pairs (i, i+delta) of matched poses).
  deltas_frames: [1]
  # true: every pose starts a pair, (i, i+delta); false: consecutive pairs (0,d), (d,2d), ... as evo's default.
  all_pairs: false
  # rpg-style windows: fractions of the ground-truth path length (Zhang & Scaramuzza 2018 use 10..50 %).
  window_fractions: [0.1, 0.2, 0.3, 0.4, 0.5]
  # A window's end pose must have a path length within this fraction of the window (evo's rel_delta_tol).
  window_tolerance: 0.1
  # At most this many windows per length (evenly spaced starts; null = every matched pose starts one).
  window_max_pairs: 100000

map:
  # A map point "fits" the reference surface when it is closer than this (m).
  within_threshold_m: 0.01
  # Percentile of point-to-surface distance reported (%).
  percentile: 95

plots:
  # Line plots draw at most this many poses (evenly decimated; statistics always use all).
  max_line_points: 20000
  # Map-error scatter draws at most this many points (random but seeded, reproducible).
  max_map_points: 200000
  # Bins of the APE histogram.
  histogram_bins: 50
  # Resolution of the PNGs (dots per inch).
  dpi: 120
