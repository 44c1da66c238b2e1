# Defaults of `vbm calibrate` (vbm/calibrate/). Units: metres, pixels, radians unless named.

detection:
  # "auto": three detectors on every image — findChessboardCornersSB allowed to grow past a
  # minimum (CALIB_CB_LARGER: the whole board, a part of it, or more), SB at the asked size, and
  # the classic findChessboardCorners — each grid refined by cornerSubPix (window kept inside one
  # square) and verified (verification: below); the verified grid with the most corners, then the
  # lowest lattice-fit residual, wins. "sb": the two SB calls only. "classic" reproduces OpenCV's
  # calibration sample exactly (fixed 23×23 px window, which on small squares latches onto
  # neighbouring corners: its left02.jpg has 1.2 px RMS), unverified as the sample is.
  detector: auto
  workers: 2                 # processes searching images in parallel (1: in this process)
  # Boards are searched on a copy downscaled so its longer side is at most this (SB's time grows
  # with the pixel count: 6.5 s per 2704×1520 image, 1.3 s at half size); corners are then refined
  # at full resolution. An image where nothing is found is searched again at full resolution.
  detect_max_side: 1000
  full_resolution_retry: true
  # The classic detector (0.08 s CPU per image at 1000 px, SB 0.2-0.9 s) runs first at the asked
  # size; when its grid is the whole board, passes verification and the pattern does not go on
  # beyond it (verification.continue_fraction), SB is not run. Otherwise (no grid, a rejected or
  # trimmed one, or a larger board than asked) the SB detectors cross-check as described above.
  classic_first: true
  # A verified part of the board (out of the image, under a hand) is used when it has at least
  # this fraction of the inner corners (and 3×3); not for stereo rigs, whose two views must
  # number the corners alike.
  partial: true
  partial_min_fraction: 0.3
  # A partial board no detector returns whole is grown from a seed (verification.growth); without
  # a verified grid, SB is asked for a 3x3 sub-board (allowed to grow) on the search copy scaled by
  # each of these factors in turn (large squares: SB returns a sub-lattice or a scrambled grid on
  # the 1000 px copy, the board's own lattice at half of it), down to seed_min_side px.
  seed_scales: [1.0, 0.5]
  seed_min_side: 400
  auto_images: 12            # --board auto searches this many evenly spaced images for the grid size
  # cv2.CALIB_CB_* names for findChessboardCornersSB. No ACCURACY: it upsamples the image (3.5x the
  # time: 0.68 -> 0.20 s CPU per GoPro image at 1000 px) for a sub-pixel accuracy that cornerSubPix
  # at full resolution gives anyway (refine_sb), with the same boards found on both real sets.
  sb_flags: [NORMALIZE_IMAGE, EXHAUSTIVE]
  # Refine SB's corners with cornerSubPix (window kept inside one square): on rendered boards this
  # halves the corner error (0.09 -> 0.047 px RMS) and removes a 1 mm bias of the flat-port distance.
  refine_sb: true
  classic_flags: [ADAPTIVE_THRESH, NORMALIZE_IMAGE, FAST_CHECK]   # as OpenCV's calibration sample
  # The classic detector of detector "auto": without NORMALIZE_IMAGE it finds more boards, faster
  # (CPU s per image at 1000 px; boards found): vbm simulate dome_board 74 views 0.43 s / 40 with the
  # sample's flags, 0.20 s / 52 without; gopro_chessboard_air 0.078 s / 17 vs 0.048 s / 18 of 20;
  # opencv_stereo_chessboard 13 of 13 either way.
  auto_classic_flags: [ADAPTIVE_THRESH, FAST_CHECK]
  subpix_window: 11          # cornerSubPix winSize (half-width; window 2·11+1 px) as OpenCV's sample; shrunk to 0.4 × the square in px
  subpix_iterations: 30      # cornerSubPix TermCriteria COUNT (OpenCV sample: 30)
  subpix_epsilon: 0.0001     # cornerSubPix TermCriteria EPS (OpenCV sample: 1e-4 px)
  charuco_min_corners: 6     # fewer ChArUco corners than this in a view: treated as "not found"
  charuco_dictionary: DICT_4X4_50   # default ArUco dictionary of ChArUco boards (the simulator's)
  charuco_marker_ratio: 0.75 # marker side / square side when --marker is not given

verification:                # every grid a detector returns is checked before use (vbm/calibrate/verify.py)
  enabled: true
  # colour: the four squares around a corner (3×3-sample patches at ± half the neighbour vectors)
  min_contrast: 6.0          # grey levels between the dark and the bright diagonal, at least
  min_contrast_ratio: 0.35   # ... and this fraction of the grid's median contrast (shadows, backscatter)
  max_spread_ratio: 0.6      # the two squares of one diagonal differ by at most this × the contrast
  # edges: each segment between neighbouring corners is dark on one side, bright on the other
  edge_offset: 0.25          # samples this fraction of the segment length to either side of it ...
  edge_span: [0.2, 0.8]      # ... at edge_samples points over this part of it (a thin white margin
  edge_samples: 7            #     at the end of a grown segment must be hit)
  # saddle: the ring around a corner crosses its mid level exactly 4 times
  ring_radius: 0.3           # ring radius as a fraction of the corner spacing ...
  ring_min_px: 2.0           # ... and at least this many px
  ring_samples: 24
  # geometry: homography of the lattice + radial k1 r² + k2 r⁴ about the image centre (soft-L1 fit)
  max_residual_ratio: 0.08   # a corner further from the fit than this × its spacing ...
  max_residual_median_factor: 4.0   # ... and than this × the grid's median residual fails ...
  max_residual_min_px: 0.75  # ... unless it is within this many px
  geometry_fscale_px: 1.0    # soft-L1 scale of the fit (px)
  # A full classic grid is a larger board's sub-grid (SB then cross-checks) when at least this
  # fraction of the corners extrapolated one step beyond one of its sides pass colour or saddle.
  continue_fraction: 0.75     # (rendered boards with a white margin: saddle passes at up to 0.67 of the corners beyond)
  # A verified grid larger than the board counts as a larger board only if its lattice fit is not
  # this many times worse than that of a board-sized grid verified in the same image (rows grown
  # along a plate's edge sit a fraction of a square off the lattice) ...
  larger_residual_ratio: 3.0
  larger_residual_floor_px: 0.1   # ... nor above this many px (× the ratio) when that grid fits very well
  # A partial board (a hand over it, tape, the image border) no detector returns whole is grown
  # from a verified grid (or a sub-lattice SB returned: every other corner, filled in) corner by
  # corner along its lattice (vbm/calibrate/lattice.py); each corner is refined (cornerSubPix) and
  # must pass the colour (in the seed's phase), saddle and edge checks above.
  growth:
    max_shift_ratio: 0.2     # cornerSubPix may move a predicted corner by at most this × its spacing
    densify_min_fraction: 0.6  # a sub-lattice's half-step points: at least this fraction must be saddles
    min_seed: 6              # fewer seed corners passing the checks: no growth
    inner_ring_radius: 0.15  # grown corners pass the saddle check on this ring too (× spacing; ≥ ring_min_px)
    # a grown corner further from the lattice fit than max_residual_ratio × spacing and
    # max_residual_median_factor × the median residual is dropped, unless within this many px
    # (the grid checks' max_residual_min_px is 0.75: a corner beside a hand or tape edge, pulled by
    # cornerSubPix, may sit 0.5-0.8 px off and still pass it)
    max_residual_min_px: 0.3
    beyond_max: 2            # more corners than this found beyond the board's size: another board, refused

video:
  candidate_frames: 150      # at most this many evenly spaced frames of a video are searched for the board
  topic: null                # ROS bag inputs: the image topic (--topic); null = the bag's only image topic
  max_frames: 30             # at most this many of them are used for the fit
  min_sharpness_ratio: 0.5   # drop frames whose board-region variance of Laplacian < ratio × median
  coverage_grid: [4, 3]      # board centre binned on this grid (cols, rows) for the spread score
  # Feature weights of the greedy farthest-point choice: board centre x, y (image fractions),
  # log of board area (distance proxy) and the two board tilt angles (rad).
  weights: {x: 1.0, y: 1.0, log_area: 0.7, tilt_x: 1.0, tilt_y: 1.0}

screening:                   # robust fit: drop outlier views, then re-fit (report: per-view RMS before/after)
  enabled: true
  factor: 3.0                # a view is dropped when its RMS in a first opencv fit > factor × median ...
  min_px: 0.5                # ... and > this many px (never drop views that are merely a bit worse)
  # ... unless the view's own grid is regular: its verification lattice fit (homography + radial,
  # per view) within this factor of the views' median. Its corners are right; what the camera fit
  # misses is the view itself (a video frame in motion: rolling shutter), which OpenCV keeps too
  # (gopro_chessboard_air frame820: 1.20 px against a 0.38 px median, lattice 0.37 px against
  # 0.33 px). null: drop every outlier.
  lattice_factor: 2.0

fit:
  criteria_iterations: 100   # calibrateCamera TermCriteria COUNT (OpenCV default 30; more is cheap here)
  criteria_epsilon: 1.0e-12  # calibrateCamera TermCriteria EPS (change of the parameter vector)

flatport:
  lens_model: opencv         # central lens inside the housing: pinhole | opencv
  # With --in-air: "joint" fits the lens to the air and the water views together (the air views
  # pin the lens, the water views the housing); "fixed" takes the lens from the air views only.
  air_mode: joint
  initial_distances: [0.005, 0.02, 0.05]   # m, lens centre -> inner glass; the best start is kept
  glass_thickness: 0.005     # m, default glass/acrylic thickness when --glass-thickness is not given
  water: sea                 # default water preset (vbm/camera/flatport.py WATER_INDEX)
  glass: acrylic             # default port material preset (GLASS_INDEX)
  n_air: 1.0                 # inside the housing
  max_nfev: 100              # Levenberg–Marquardt iterations at most (each: one Jacobian, one or more steps)
  ftol: 1.0e-10              # relative cost change to stop
  xtol: 1.0e-10
  loss: linear               # squared pixel error (the Gaussian corner-noise maximum likelihood)
  max_distance: 0.5          # m, distances beyond this are clipped (a flat port farther than this is a tank wall)

model_choice:
  candidates: [pinhole, opencv, rational, fisheye]   # --model auto tries these (flatport added when under water)
  folds: 5                   # leave-images-out folds (leave-one-out if there are fewer images)
  # LM iterations of the folds' central fits (null: fit.criteria_iterations). Fewer than the final
  # fit's: a fold is judged by its held-out error, which settles long before the parameter vector
  # stops changing (fisheye folds most of --model auto's time).
  fold_iterations: null
  workers: 2                 # candidates cross-validated at once (threads; OpenCV's fits release the GIL)
  # "distance": each fold holds out a block of board distances (tests extrapolation in depth, where
  # refraction absorbed into distortion fails); "interleaved": view i in fold i mod k.
  folds_by: distance
  # A more complex model must lower the held-out RMS by this fraction to beat a simpler one.
  min_improvement: 0.03
  complexity: [pinhole, fisheye, opencv, rational, flatport]   # simplest first
  # Under water (--water/--glass/--glass-thickness/--in-air given), flatport wins a tie (within
  # min_improvement of the best held-out error): boards cover a few distances, and only the
  # refractive model holds beyond them (bench/calibration_depth.py).
  prefer_flatport_under_water: true

stereo:
  max_pair_rms_px: 5.0       # pairs with a per-view stereo RMS above this are reported as suspect

report:
  min_images: 10             # fewer views than this: warning "too few images"
  coverage_grid: [8, 6]      # image cells (cols, rows) for the coverage heat map and score
  min_coverage: 0.6          # fraction of cells with a corner; below: warning "poor coverage"
  max_rms_px: 0.5            # RMS above this: warning (mapping needs 0.2-0.5 px)
  residual_scale: 100        # residual arrows are drawn this many times longer than they are
