# vbm track --method rt3dp: stereo Projection-based Matching with a 1-step GA (seed 000, RT-3DP).
# Units: metres, pixels, degrees where named. Every number the tracker uses lives here.

fps: 30.0                    # frame rate given to image sequences without timestamps
decode_queue: 4              # stereo pairs decoded ahead in a background thread (overlaps decoding and the GA)
threads: 1                   # numba threads for the fitness: 1 is fastest on a shared 2-core machine
                             # (decoding runs in its own thread meanwhile); more pays only on idle cores

search_model:                # the evaluation-point grid around the left image centre (eq. 6)
  x_min_px: -120             # the paper's -120 ... +120 px across
  x_max_px: 120
  y_min_px: -110             # and -110 ... +110 px down
  y_max_px: 110
  e1_px: 12                  # e1: grid step in x (px); 21 × 19 = 399 points at 12 px
  e2_px: 12                  # e2: grid step in y (px)
  min_saturation: 0.08       # hue is ignored on points greyer than this (0..1): hue is undefined on grey

fitness:                     # F = (F_H + F_B)/2, eq. 1-3, with mean (not summed) differences
  blur_sigma_px: 1.5         # Gaussian blur of both images before sampling: widens the basin the GA climbs
  hue_scale: 6.0             # F_H = 1/(1 + mean|ΔH|/hue_scale); hue in 0..256 units (one ≈ 1.4°)
  brightness_scale: 6.0      # F_B = 1/(1 + mean|ΔB|/brightness_scale); brightness 0..255
  brightness_zero_mean: true # compare brightness after removing each camera's mean offset (gain, light)
  margin_px: 1.0             # a point closer than this to an image border counts as out of view
  flatport: corrected        # behind flat ports: corrected = each camera's central model fitted over depth.search_min_m ..
                             # search_max_m plus every model point's exact-refraction offset, taken once per frame at the
                             # predicted pose (sub-pixel, ~constant over the search box); exact = solve the refraction
                             # for every point of every candidate (same optimum, ~2x the time per frame)
  roi_margin_px: 24          # only image regions the GA can reach (+ this blur/safety border) are converted; 0 = whole images

depth:                       # ẑ of a new model: its left rays placed on z_H = ẑ, matched in the right image
  search_min_m: 0.3          # the first model's sweep (uniform in inverse depth) from here ...
  search_max_m: 3.0          # ... to here
  search_steps: 200          # samples of that sweep
  refine_half_range_m: 0.04  # later models: ± this around the chained depth, then a finer pass
  refine_steps: 21           # samples of each refinement pass (then a parabolic peak)
  fixed_m: null              # a number here skips the stereo measurement (a known altitude)
  per_point: true            # beyond the paper: each model point gets its own depth by a stereo plane sweep
  per_point_half_range_m: 0.08  # ± this around ẑ (objects and relief on the seabed)
  per_point_steps: 25        # depth samples of the sweep (6.7 mm apart at ±80 mm), then a parabolic peak
  patch_radius_px: 3         # a (2r+1)² patch of left pixels is matched in the right image ...
  patch_step_px: 2.0         # ... with its pixels this far apart (a 13 px wide footprint)
  min_distinctiveness: 1.2   # keep a point's depth only if the second-best cost is this × the best
  min_cost_contrast: 2.0     # and that second-best cost is at least this (grey levels): no flat patches

ga:                          # real-coded genes (x, y, z, ε3): the pose of the current rig in the model's
  seed: 0                    # numpy Generator seed: same seed, same run
  population: 24             # individuals, kept from frame to frame ("1-step GA")
  generations_per_frame: 4   # generations evolved on each video frame
  elites: 2                  # best individuals copied unchanged into the next generation
  tournament: 3              # tournament size of the parent selection
  blend_alpha: 0.3           # BLX-α crossover: children uniform in the parents' box widened by α
  mutation_rate: 0.35        # probability that a child's gene gets Gaussian noise
  sigma_init: {x_m: 0.004, y_m: 0.004, z_m: 0.006, e3_deg: 0.6}     # mutation σ at start
  sigma_min: {x_m: 0.0002, y_m: 0.0002, z_m: 0.0004, e3_deg: 0.03}  # σ never shrinks below this
  sigma_max: {x_m: 0.02, y_m: 0.02, z_m: 0.03, e3_deg: 3.0}         # nor grows above this
  sigma_up: 1.25             # 1/5 success rule: σ × this when more than target_success children improve
  sigma_down: 0.85           # σ × this otherwise
  target_success: 0.2        # Rechenberg's 1/5
  immigrants: 0.1            # fraction of children drawn uniformly in the search box (re-finds a lost track)
  search_half_width: {x_m: 0.04, y_m: 0.04, z_m: 0.06, e3_deg: 6.0} # genes stay within ± this of the best

model_update:                # when the search model is regenerated from the current frame
  every_frames: 0            # 1 = the paper (every 33 ms frame); 0 = only when the model has moved:
  max_shift_px: 60           # the model has slid this far in the left image (translation + turn at the grid corner)
  max_rotation_deg: 4.0      # or turned this much about the viewing axis
  min_fitness_ratio: 0.97    # ... and the GA has converged: best F >= this × its recent mean (else wait)
  fitness_smoothing: 0.8     # "recent mean" above: F_mean ← b·F_mean + (1-b)·F each tracked frame
  hard_limit_factor: 1.6     # but never wait beyond this × the shift/turn limits (the model leaves the view)
  polish_generations: 4      # extra generations on the update frame: its motion is frozen into the chain

tracking:
  min_fitness: 0.3           # below this best F the frame is 'lost' (no pose written, model kept)
  constant_velocity: true    # shift the population by the last per-frame motion before each frame
  velocity_smoothing: 0.6    # v ← a·v + (1-a)·(last motion): smoothing of that prediction

maps:
  map2d_resolution_m: 0.001  # R_map of eq. 6: metres per map2d.png pixel
  map2d_margin_px: 20        # black border around the mosaic
  max_side_px: 8000          # largest side of either mosaic; a larger map is drawn coarser (eq. 6) or cut (dense)
  dense_mosaic: true         # also map2d_dense.png: the left image under each model warped onto the seabed
  colmap_images: true        # write colmap/images/: each model frame's left image undistorted to colmap/cameras.txt's
                             # camera, so COLMAP / OpenMVS / vbm map can densify the export (one more decode pass)
