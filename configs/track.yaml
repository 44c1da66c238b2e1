# vbm track — monocular feature SLAM settings. Pixels (px) are of the undistorted lens model.
seed: 0                         # OpenCV/numpy RNG seed: same input + config -> same output
opencv_threads: 1               # OpenCV's worker pool during a run (null: OpenCV's default, one per core): the
                                # run's own threads already fill both cores; aqualoc clip, same trajectory, loop
                                # CPU 67.7/74.8 -> 63.1/66.1 ms/frame with 1 (two runs each, load ~5), loop
                                # 9.1/9.6 -> 10.6/10.3 fps; the tracking thread +2-3 ms (its KLT no longer split)

camera:
  flatport_working_distance_m: 2.0   # flat port: typical camera-to-scene distance (m); --working-distance
  flatport_depth_range_factors: [0.5, 2.0]   # the dive's depths, as factors of it (the issue's 4x altitude range)
  flatport_depth_range_m: null       # or [min, max] in m (--depth-range MIN:MAX), over the factors
  flatport_fit: depth_range          # depth_range: central model over the range, centre free on the axis;
                                     # exact: plus exact-refraction corrections (needs scale.altitude_m or
                                     # markers; experimental: see the README's Track paragraph);
                                     # auto: exact when the scale is metric, else depth_range;
                                     # one_plane: fitted at the working distance only (the old model);
                                     # approx_exact: depth_range while tracking, then each map scaled so its
                                     # frames' median scene depth is the working distance (approximate, not
                                     # metric) and the offline refinement on exact refraction (experimental)
  approx_exact_ba_passes: 2          # approx_exact: before the refinement, the global BA this many times on exact
                                     # residuals at that scale, then the scale measured again (0: once, no BA)

scale:
  altitude_m: null              # known camera-to-scene distance at initialisation (m, the first keyframe's
                                # median point depth, e.g. from an altimeter): makes the map metric (--altitude)
  markers_layout: null          # markers_layout.yaml whose fiducials' SIZES (never their poses) fix the scale at
                                # initialisation: seen in both views, triangulated, compared with the layout (--scale-markers)
  markers_min_angle_deg: 1.0    # a fiducial counts only if its corners' two rays meet at this angle or more (depth precision)
  markers_max_wait_frames: 300  # frames a map waits for a pair of views that both see a fiducial; then it starts
                                # without (not metric; run.json says so)

frontend:
  process_width: null           # tracking width (px); null = auto: auto_width for inputs wider than auto_min_ratio x it; native; or a number
  auto_width: 960               # auto's width: past ~1000 px more pixels cost time, not pose accuracy (bench/track_speed.py --sweep)
  auto_min_ratio: 1.25          # auto leaves inputs up to this x auto_width as they are (a 968 px clip is not resampled)
  pixel_reference_width: 640    # every *_px setting in this file is given at this width; scaled by processing width / this
  pixel_noise_settings: [ransac_px, outlier_px, max_outlier_px, max_reproj_px, huber_px, ba_outlier_px, sim3_px, attach_px,
                         epipolar_px, forward_backward_px, keyframe_refine_max_px, fuse_px]
                                # of those, the tolerances of feature-localisation noise: scaled up with the width
                                # but never below their value here (noise stays ~1 px on small images; windows scale both ways)
  pixel_noise_max_scale: 1.0    # ... and never above it x this: a KLT track or corner is localised to ~1 px at any
                                # processing size (a 4K frame area-averaged to 960 px is cleaner, not noisier); survey
                                # at 960 px, gates x1.5 -> x1: ATE 3840x2160 0.45 -> 0.29 mm, 1920x1080 0.38 -> 0.28,
                                # 1280x720 0.45 -> 0.38 (640 px: 0.34, 0.36, 0.43)
  aspect_tolerance: 0.01        # camera file vs frames: width and height ratios this close (relative) are one uniform scale
  decoder: auto                 # videos: auto = PyAV (grey at the processing size straight from the luma plane,
                                # no full-size BGR) when frames are scaled down and PyAV is installed, else cv2
                                # (OpenCV's capture); or cv2 / av. 3840x2160 -> 960: 71 -> 23 ms decode CPU/frame
  decode_ahead: 6               # frames decoded (and resized) ahead in a background thread
  keep_prepared_mb: 256         # an input whose grey frames (processing size) fit in this many MB keeps them for
                                # the offline refinement instead of decoding it again (0: always decode again)
  clahe:
    enabled: true               # CLAHE on luminance: lifts low underwater contrast
    clip_limit: 2.0             # contrast limit per tile (OpenCV default 40 is far too strong)
    tiles: 8                    # tiles per image side
    adaptive:                   # raise the clip limit on hazy frames (turbid water: little texture contrast left)
      enabled: true
      target_contrast: 2.0      # grey levels of texture contrast (robust spread of a band-pass at 3-18 px, every
                                # other pixel) below which the clip grows as target / measured: clear survey frames
                                # 2.3-5.1, reef_lens 2.9-4.3, basin 5.4-7.7 (all left at clip_limit), the turbid
                                # survey 0.5-0.6 (clip 7-9), its white-out past frame 200 0.1-0.2
      max_clip_limit: 12.0      # at most (clip 8 on the turbid survey: 2x the frames posed of clip 2)
      min_texture_ratio: 0.5    # boost only when that band holds this x the pixel-scale spread: a frame of
                                # sensor noise alone measures ~0.15, textured frames 0.9-2
      every_n_frames: 3         # measure the clip on every n-th frame of a video and keep it in between (the
                                # measure is ~45 % of preparing a frame: AQUALOC 3.4 of 7.5 ms CPU)
      min_median_grey: 16       # no boost on dark frames (median grey below this): haze is bright, a dark frame's
                                # texture is a few quantisation levels (a 2 %-bright stretch boosted gave a map
                                # with 1.45 % ATE, 0.11 % without the boost)
  flat_field:                   # the video's radial brightness falloff (vignetting, a port's darker rim, a light's
                                # falloff) measured on its first frames and removed before CLAHE (vbm.slam.flatfield)
    enabled: false              # opt-in: on the housings survey (640x480, 300 frames, seeds 0 1 2, exact refraction)
                                # it halved the GoPro port's ATE (5.3 -> 2.9 mm median, seed 2 12.7 -> 4.4) and the
                                # 30 mm tube's (4.7 -> 2.8) but cost the deep glass port (3.7 -> 5.8 mm, 1-s RPE
                                # 0.43 -> 0.49 %) and the no-port video (0.34 -> 0.36 %): not a general gain (README)
    frames: 20                  # frames sampled in a pre-pass over the start of the video (per-pixel median)
    every: 5                    # every n-th frame (the scene must move for its texture to average out)
    degree: 3                   # log falloff: polynomial of this degree in r^2 about the principal point
    max_gain: 2.0               # the rim is lifted by at most this factor (never darkened)
    min_corner_gain: 1.05       # below this corner gain nothing is applied (no falloff worth a multiply)
  illumination:                 # moving caustics (sunlit shallow water, pools): the grey image divided by its local
                                # mean (Gaussian sigma_px) before CLAHE, so corners and patches follow the seabed's
                                # albedo, not the light nets that sweep it (Frontend.normalise_illumination). Pool
                                # proxy (configs/simulate/pool.yaml, 220 stills at 1 Hz, --fps 1): ORB ratio matches
                                # between consecutive stills right 0-6 % -> 29-57 %, posed 19.1 -> 43.6 % (seed 1:
                                # 10.9 -> 42.7 %), still in 2-17-frame maps. Off: on a reef the shading of the relief
                                # is texture too (1 fps survey, --stride 15: 100 % posed in 7 maps, main 257 frames,
                                # 0.092 % ATE -> 93.6 % in 14 maps, main 107 frames, 0.83 m); sample_data 0.22 -> 0.24 mm
    normalise: false
    sigma_px: 3.0               # the local mean's scale: wider than grout and mottling, narrower than a caustic cell
    offset: 8.0                 # grey levels added to both before dividing: dark pixels' noise is not blown up
  specks:                       # hazy frames (contrast below target): no ORB keypoints on bright particle specks (marine snow,
                                # backscatter), which outrank the seabed's weak corners there; Frontend.speck_free
    enabled: true
    size_px: 7                  # blobs narrower than this (the top-hat's opening)
    factor: 4.0                 # standing out by this x the frame's top-hat spread (90th percentile - median)
    margin_px: 4                # the mask grown by this around each speck
  auto_mask:                    # find burnt-in overlays (timestamps) when no --mask is given
    enabled: true
    frames: 20                  # frames sampled in a pre-pass over the start of the video
    every: 5                    # sample every n-th frame (the scene must move under the overlay)
    max_range: 15               # grey levels: a pixel varying less than this is static (video codecs add ~10)
    max_static_fraction: 0.2    # a mask hiding more than this of the image: a still camera, give up (no mask)
    dilate_px: 6                # grow each overlay text line by this margin (px)
    extend: 0.5                 # and sideways by this x its width: the changing digits never look static
  orb:
    n_features: 1000            # keypoints kept per keyframe after grid bucketing
    n_detect: 2500              # keypoints ORB detects before bucketing (more than kept, for an even spread)
    scale_factor: 1.2           # pyramid scale step (ORB-SLAM's 1.2)
    levels: 8                   # pyramid levels (ORB-SLAM's 8)
    edge: 19                    # border / patch size in px (31 at full scale in ORB; 19 keeps more near the edge)
    fast_threshold: 10          # FAST corner threshold; low, since underwater contrast is low
    n_features_wide: 2500       # keypoints kept on frames located by descriptors (wide baseline: stills, low
                                # frame rates): 1 fps survey frames 0.45 m apart at 1.3 m share ~50 % of the view and
                                # give 60-100 ratio-test inliers from 1000 keypoints, 120-340 from 2500
    n_detect_wide: 5000         # ... of this many detected
    grid_cols: 8                # bucketing grid columns
    grid_rows: 6                # bucketing grid rows

klt:
  window: 17                    # Lucas-Kanade window (px): 17 is as accurate as 21 on the basin and ~35 % cheaper
  haze_window: 31               # on hazy frames (texture contrast below frontend.clahe.adaptive.target_contrast): the texture is weak,
                                # a wider window measures it to a fraction of the noise (KLT.window)
  levels: 3                     # pyramid levels above the image (handles ~ 2^3 x window motion)
  guided_levels: 3              # levels when seeded by the predicted pose (a frame whose pose then fails or is thin is
                                # tracked again at levels). 1 gives the same tracks (median 0.0002 px apart; prediction
                                # error median 0.1-0.9 px) for 20-28 % less KLT (1080p survey 15.9 -> 11.5 ms, AQUALOC
                                # 15.2 -> 12.3) but ATE rose on every clip tried (1080p survey 0.25 -> 0.41-0.44 mm,
                                # sample_data 1.35 -> 1.42, its 10 fps stride 1.40 -> 1.51); 2: 0.25 mm (one run)
  iterations: 20                # iterations per level
  eps: 0.03                     # convergence threshold (px)
  max_error: 30.0               # mean absolute patch difference above which a track fails
  forward_backward_check: false # track back and compare: twice the cost; PnP-RANSAC already rejects outliers
  forward_backward_px: 1.0      # allowed forward-backward discrepancy (px) when the check is on
  split_points: 300             # a frame's KLT with this many points or more runs half of them in a helper thread
                                # (the same tracks to the bit; the tracking thread is the loop's critical path); 0: off
  keyframe_refine: true         # at a keyframe, re-track features from an earlier keyframe's image (bounds KLT drift)
  keyframe_refine_from: first   # first: the track's first keyframe still in memory; last: the previous keyframe
  keyframe_refine_images: 5     # keyframe images kept for it (grey, 0.3 MB each at 640x480)
  keyframe_refine_max_px: 2.0   # a refinement moving a feature further than this is ignored

initializer:
  n_features: 1000              # ORB keypoints on the reference frame
  min_matches: 100              # tracks needed to attempt; fewer -> new reference frame
  min_track_fraction: 0.5       # reset the reference when fewer of its features survive
  max_frames: 90                # reset the reference after this many frames without success
  min_flow_px: 12.0             # do not attempt before the median image motion reaches this
  ransac_px: 1.5                # RANSAC threshold for H and E (px)
  ransac_iterations: 500        # RANSAC iterations for H and E
  ratio_h_threshold: 0.45       # choose the homography when S_H/(S_H+S_E) exceeds this (ORB-SLAM)
  max_reproj_px: 2.0            # triangulated points must reproject within this in both views
  min_point_parallax_deg: 0.5   # a point counts only with at least this parallax
  min_triangulated: 80          # at least this many good points
  ambiguity_ratio: 0.75         # refuse when the second-best motion hypothesis has this fraction of the best's points
  min_good_fraction: 0.6        # of the RANSAC inliers, this fraction must triangulate well
  min_median_parallax_deg: 1.5  # median parallax: the guard against pure rotation / tiny baselines
  ba_iterations: 20             # Ceres iterations of the two-view BA after initialisation

tracking:
  ransac_px: 2.5                # PnP-RANSAC inlier threshold (px)
  ransac_iterations: 60         # PnP-RANSAC iterations (KLT outliers are few)
  refine_iterations: 10         # LM iterations of the pose-only refinement
  outlier_px: 2.5               # after refinement, residuals above this are outliers
  max_outlier_px: 6.0           # ... or wider, up to this, when the frame's residuals are noisier (haze: 95 % of a
                                # 2-D Gaussian of the residuals' own median; tracking.outlier_gate); on hazy frames only
                                # (SlamSystem.process: opened on clear ones it let in mismatches, reef_lens 1.33 -> 1.69 mm)
  refraction_passes: 2          # exact refraction: re-linearisations of the corrections in pose refinement
  min_inliers: 25               # fewer inliers -> lost
  max_velocity_time_ratio: 10.0 # constant-velocity prediction over uneven frame gaps: extrapolate at most this x the last gap

wide_baseline:                  # ORB descriptor tracking when KLT cannot follow (stills, low frame rates, --stride)
  enabled: true
  klt_min_inliers: 60           # KLT+PnP with fewer inliers than this (or than the fraction below) is "thin"
  klt_thin_fraction: 0.3        # ... or fewer than this x the map points tracked at the last keyframe
  window: 10                    # last keyframe + this many covisible ones: the local map searched
  search_radius_px: 80.0        # guided search window around the predicted projection (px): ~0.15 x a 640 px image
  match_ratio: 0.8              # best / second-best Hamming ratio in that wide window
  guided_enough: 80             # fewer PnP inliers from the guided search -> also try unguided matching
  unguided_ratio: 0.8           # Lowe ratio for unguided descriptor matching against the local map
  max_hamming: 64               # descriptor distance accepted (of 256 bits)
  ransac_iterations: 300        # PnP-RANSAC iterations (descriptor matches hold many outliers)
  min_inliers: 30               # PnP inliers to accept a wide-baseline pose
  refine_radius_px: 10.0        # TrackLocalMap: search window around each point projected by the found pose (px)
  refine_ratio: 0.9             # its best / second-best Hamming ratio
  max_turn_deg: 5.0             # a thin KLT pose neither the local-map search nor descriptors confirmed, turning more than
                                # this from the motion model's prediction, is solved again with that rotation as a prior:
                                # a strip of overlap at one image edge (low frame rates) barely fixes the rotation about it
  turn_prior_deg: 2.0           # that prior's sigma (deg), against a 1 px reprojection noise
  min_added: 10                 # a thin KLT frame keeps its KLT tracks when TrackLocalMap re-finds fewer points than this
  epipolar_px: 2.0              # candidate tracks re-found within this distance of their epipolar line (px)
  epipolar_ratio: 0.8           # best / second-best Hamming ratio among the keypoints near that line
  keyframe_min_gap: 1           # a wide-baseline frame may become a keyframe right after the last one
  init_ratio: 0.8               # Lowe ratio for reference <-> frame matching at initialisation
  init_max_frames: 30           # frames a reference is kept while KLT is dead but descriptors still match it
  restart_min_triangulated: 80  # a new map begun at a loss from the last frame (then joined to the old one by it)
                                # needs this many points (as initializer.min_triangulated). 50 joins the 1 fps
                                # survey's turns too (27 -> 3 maps, 100 % posed) but each joint's scale is 3-5 %
                                # off, so the one trajectory's ATE is 0.76 % of the path (80: 15 maps, main 0.10 %)
  chain:                        # a low-rate frame (>= keyframes.min_gap_s after the last) the local map cannot locate
                                # (a low pass at 1 fps: ~55-65 % overlap with the last frame, ~10-30 % with the one
                                # before, too few points for PnP) is posed by its relative motion to the last keyframe
                                # (homography or essential matrix), scaled by the depths of the map points the keyframe
                                # observes near the matched keypoints (vbm/slam/chain.py), before a new two-view map is
                                # begun (restart_*)
    enabled: true
    match_ratio: 0.8            # Lowe ratio of frame <-> keyframe ORB matches
    min_inliers: 50             # matches, and points they triangulate, at least (the motion: initializer's model
                                # selection and checks; essential matrix alone: wrong on a flat seabed, a forward
                                # motion for a sideways one)
    pair_px: 12.0               # a two-view point and the keyframe's map point observed this near it (px): a depth pair
    min_depth_pairs: 15         # at least this many: the median ratio of their depths is the scale (with 8, steps of
                                # seed 2's low pass came out 15-20 % short; the camera's speed instead when fewer: 38
                                # frames of seed 2 chained by it, its main map 0.36 -> 0.67 % of its path)
    max_scale_error: 0.03       # standard error of their log depth ratio at most this
    attach_px: 2.0              # a map point observed this near a matched keyframe keypoint is seen in the frame ...
    max_known_px: 3.0           # ... and must reproject within this (median, px) by the scaled pose ...
    min_known: 6                # ... when there are this many
  cull_min_visible: 6           # found/visible culling: judge a point once it should have been seen this often
  cull_found_ratio: 0.25        # and kill it when found in fewer than this fraction of those frames (ORB-SLAM)

keyframes:
  min_gap: 2                    # frames between keyframes at least
  min_gap_s: 0.25               # ... unless the last keyframe is this old (s): below ~8 fps every frame may be one
  max_gap: 20                   # and at most
  tracked_ratio: 0.8            # new keyframe when tracked points < this x those at the last keyframe
  min_tracked: 120              # or when fewer than this many are tracked
  orb_ahead: true               # a frame that will likely be a keyframe (its tracked points falling as they fell the frame
                                # before) has its ORB extracted beside its tracking, not after it (the same keypoints;
                                # AQUALOC: the tracking thread waited ~13-15 ms per keyframe for them)
  target_tracks: 700            # candidate + mapped tracks kept alive (new ones are added at keyframes)
  min_feature_distance_px: 10.0 # a new candidate must be this far from existing tracks

mapping:
  min_parallax_deg: 1.0         # candidate tracks triangulate once their parallax reaches this
  max_reproj_px: 2.0            # new points must reproject within this in both keyframes
  search_radius_px: 12.0        # window for guided matching of projected local map points
  max_hamming: 60               # ORB descriptor distance accepted in guided matching (of 256 bits)
  match_ratio: 0.85             # best / second-best Hamming ratio in guided matching
  async_ba: true                # local BA in a child process beside tracking (collected at the next keyframe: deterministic)
  window: 8                     # covisible keyframes optimised with the new one in local BA
  min_covisible: 15             # shared points for a keyframe to enter the local window
  ba_iterations: 8              # Ceres iterations of local BA
  huber_px: 2.0                 # Huber loss scale (px)
  ba_outlier_px: 3.0            # observations with residual above this after BA are removed
  attach_px: 2.0                # a keyframe ORB keypoint this close to a tracked map point gets its id
  drop_reproj_factor: 3.0       # a candidate reprojecting worse than this x max_reproj_px is a bad KLT track: dropped
  kf_cull_min_points: 20        # keyframes with fewer points are never culled
  kf_redundant_observers: 3     # a point is redundant in a keyframe when this many other keyframes see it (ORB-SLAM)
  kf_redundancy: 0.9            # remove a keyframe when this fraction of its points is seen by >= 3 others
  kf_cull_min_link: 0.5         # ... and the keyframes before and after it still share this x its points (a chain of
                                # overlapping views: culled in cascade, two left 73 frames apart with 20 % in common
                                # folded 0.6 deg over a flat seabed, 1080p survey at 960 px 5.1 mm ATE vs 0.5 unculled)

place_recognition:
  words: 1000                   # size of the online binary vocabulary (descriptors from the first keyframes)
  min_word_distance: 40         # a new word must differ from existing ones by this many bits

relocalization:
  every_n_frames: 2             # try to relocalise every n-th lost frame (ORB extraction costs ~18 ms)
  candidates: 6                 # keyframes proposed by place recognition
  recent_keyframes: 3           # the most recent keyframes are always tried too
  match_ratio: 0.8              # Lowe ratio for descriptor matching
  max_hamming: 64               # descriptor distance accepted
  ransac_iterations: 300        # PnP-RANSAC iterations (many outliers here)
  min_inliers: 30               # inliers to accept a relocalisation
  accept_inliers: 100           # stop trying more candidates once this many inliers are found
  window: 8                     # covisible keyframes searched by projection after the first PnP
  search_radius_px: 10.0        # projection-search window (px)
  projection_ratio: 0.9         # best / second-best Hamming ratio in that projection search
  new_map_after_frames: 60      # lost this long -> start a new map segment
  new_map_after_s: 4.0          # ... or this long in time (s): 60 frames are 4 s at 15 fps but a minute of 1 Hz stills
  bridge:                       # lost at video rate (frames < keyframes.min_gap_s apart): a new map starts at once from
                                # the last posed frame, and is merged by that shared frame when it initialises
    enabled: true
    radius_px: 12.0             # an old-map point projected into the shared frame pairs with new points this close (px)
    min_pairs: 20               # depth-ratio pairs needed for the merge's scale (their median)
    max_spread: 0.35            # robust std of their log depth ratios above this: no merge (the maps stay apart;
                                # a new map's first points come from a short baseline: 0.1-0.2 when both are right)
    max_scale_error: 0.03       # and the median's standard error (relative scale) at most this
    speed:                      # no pairs and no plane (three consecutive frames see nothing in common): the scale
                                # from the camera's speed, the old map's last step against the new map's first
      enabled: true
      max_change: 0.25          # not when the old map's last two speeds differ by more than this (relative)
    retry_keyframes: 10         # a refused merge is tried again at this many later keyframes (the new map grows
                                # over the shared frame) and once more after the last frame
    plane:                      # too few depth-ratio pairs (low frame rates: the two maps see different parts of
                                # the shared frame): the scale from the seabed plane each map's points lie on
      enabled: true
      min_points: 30            # points of each map in front of the shared camera
      max_residual: 0.08        # robust spread of their distances from the plane, over the camera's distance to it
      max_angle_deg: 8.0        # the two planes' normals (in the shared camera's frame) within this angle

twin_keyframes:                 # after the last frame: a frame that is a keyframe of two joined maps (a shared-frame
                                # merge) becomes one keyframe; their observations of one feature fuse into one point
  enabled: true
  fuse_px: 1.5                  # the same image place within this (px) ...
  max_log_depth: 0.05           # ... the same depth from the frame within this (|log ratio|) ...
  max_hamming: 64               # ... and ORB descriptors within this distance

global_ba:
  enabled: true                 # bundle-adjust all keyframes at the end
  iterations: 30                # Ceres iterations
  max_keyframes: 400            # larger maps are adjusted in windows of this many (bounded memory on long dives)
  window_sweeps: 1              # passes over those windows (forth, back, ...): each lets corrections travel further, and costs as much
  huber_px: 2.0                 # Huber loss scale (px)
  outlier_px: 3.0               # observations above this after global BA are removed
  connect_min_shared: 30        # a map joined by a shared frame keeps a fixed keyframe of its own (its gauge) until
                                # this many shared points connect it to the rest (a later merge or loop fused them)

registration:                   # after the last frame (recorded input): every frame tracking left without a pose is located
                                # in the final map by ORB descriptors and PnP-RANSAC, before the refinement (COLMAP's
                                # registration of the leftover images); vbm/slam/registration.py
  enabled: true
  max_frames: 2000              # unposed frames tried at most (an even subset beyond: their ORB features are kept in memory)
  passes: 3                     # repeated while frames get registered: a run of unposed frames fills in from its ends
  neighbour_frames: 10          # the nearest posed frame within this many frames on each side predicts the pose
  window: 10                    # that frame's reference keyframe + this many covisible ones: the local map searched
  search_radius_px: 80.0        # guided search window around the predicted projections (px)
  bow_candidates: 10            # otherwise the keyframes of every map most similar by bag of words are matched
  ransac_iterations: 300        # PnP-RANSAC iterations (descriptor matches hold many outliers)
  min_inliers: 40               # PnP inliers to accept a registration (tracking's relocalisation asks 30: here nothing
                                # follows to catch a wrong pose)
  accept_inliers: 100           # a guided pose with this many inliers is taken without trying place recognition
  outlier_px: 2.0               # residual above this after refinement: an outlier (px)
  max_rms_px: 1.2               # RMS reprojection error of the inliers at most this (px)
  min_spread: 0.08              # the inliers' 5-95 % box covers at least this fraction of the image (not a clump)
  as_keyframes: true            # a registered frame joins its map as a keyframe with new points triangulated (COLMAP's
                                # incremental registration: the next leftover frame may register on them) ...
  keyframe_min_new_points: 20   # ... when it brings at least this many (a hovering camera's frames add none: frames stay)
  two_view:                     # PnP finds too few map points (a low frame rate: the frame overlaps its neighbour widely,
                                # the map's points only in a band): relative pose to the neighbour keyframe, map scale
    enabled: true
    match_ratio: 0.8            # Lowe ratio for frame <-> keyframe descriptor matches (and new points' matches)
    ransac_px: 1.5              # essential-matrix RANSAC threshold (px); also the new points' reprojection bound
    min_inliers: 50             # essential-matrix inliers that triangulate well, at least
    min_parallax_deg: 1.0       # per new point
    min_median_parallax_deg: 3.0 # the pair's median parallax: below it the two-view depths (and the scale) are too weak
    min_depth_pairs: 12         # matched keypoints that are map points: their depth ratios give the scale
    max_scale_error: 0.03       # standard error of the log scale (depth ratios or seabed plane) at most this
    max_known_px: 3.0           # the map's own matched points must reproject within this (median, px) by the scaled pose
    min_known: 6                # ... when there are at least this many (a median of 1-5 points is a few matches' noise;
                                # the 1 fps survey's lost frames had 1-5 at 3.2-30 px: 13 -> 7 maps with bridging below)
    velocity_scale: true        # neither gives a scale: the baseline the camera's speed between the neighbour and the
                                # frame beyond it predicts (constant velocity; the 1 fps survey's first frame, whose
                                # band of overlap holds relief the plane test refuses) ...
    defer_unchecked_velocity: true  # ... but not for a frame of a run gap closure places by both ends (main-map frames
                                # on both sides past unposed / small-map frames) when fewer than min_known map points
                                # check it: left to gap closure (the 1 fps survey seed 1: frames 1215-1425 placed by
                                # such guesses, 1-39 px off on their few known points, the main map ~1 m off there)
  sift:                         # ORB's two views fail too (a turn at 1 fps): the motion to the neighbour keyframe
                                # from SIFT, its scale from the SIFT tracks over the neighbour, the record beyond it
                                # and the frame (_Registrar.sift_view, vbm/slam/sift_pair.py). Off: on the 1 fps
                                # survey it placed 2 frames (seed 0: still 7 maps, main map 0.092 -> 0.098 % ATE;
                                # seed 1, not tuned on: 90.7 -> 91.1 % posed, 2 -> 3 maps): the frames left in small
                                # maps are 2-10 records from the main map (README, 2026-12-18)
    enabled: false
    records: 2                  # SIFT extracted on the records this near a frame to register
    n_features: 2000            # SIFT keypoints per image (~50 ms at 640x480)
    ratio: 0.8                  # Lowe ratio of RootSIFT matches
    epipolar_px: 2.0            # ORB keypoints within this distance of their epipolar line under SIFT's motion compete
    orb_ratio: 0.8              # best / second-best Hamming ratio among them
    max_hamming: 64             # ORB descriptor distance accepted (of 256 bits)
    depth_spread: 1.5           # ORB points kept between the SIFT points' 5th / 95th depth percentiles / and x this
    inlier_px: 2.0              # three-view scale: a SIFT track's reprojection in the two other views at most this
    three_view_min_tracks: 8    # SIFT tracks over the three views that agree on the scale, at least
    three_view_min_parallax_deg: 0.5
  small_maps:                   # the frames of a small map (a 1 fps survey's turn: 3-6 frames, too few points for a
                                # Sim(3) to be verified) registered one by one into the main map, which holds the frames
                                # before and after it in time; a frame that fails keeps its pose in its own map
    enabled: true
    max_frames: 10              # maps with at most this many posed frames (the main map: the one with the most)
    min_inliers: 25             # PnP inliers enough when its own map confirms the pose (below); else min_inliers above
    max_rotation_deg: 2.0       # its rotation to a neighbour it shares with its own map (a twin keyframe, a frame
                                # registered before) within this of that map's rotation between them ...
    max_direction_deg: 10.0     # ... and the direction of the step between them within this of that map's, where
    min_step: 0.05              # the step is at least this x the scene depth (a video frame's step is the poses' noise)
    bridge_rounds: 2            # then a small map with frames registered there moves whole by them (one: its two poses,
                                # scale from depth ratios, else the camera's speed; two or more: fitted to all, scale
                                # from their span) and the passes run again; this many times (and a last join after them)
    bridge_max_rotation_deg: 3.0  # a registered frame (two or more) or another frame found in the main map (its PnP)
    bridge_max_offset: 0.25     # this far from where the join puts it (deg; x the span / its scene depth) refuses it
    defer_two_ended: true       # a map with one frame registered there whose run has main-map frames on both sides is
                                # left to gap_closure (placed by both ends) instead of moved by that one frame
  gap_closure:                  # a run of small maps left between two frames of the main map (a 1 fps turn) placed by
                                # both ends: the chain of its maps' own motions and the two-view steps between them must
                                # close on the main map's frame after it (vbm/slam/gap_closure.py)
    enabled: true
    speed_records: 5            # the prior lengths: the main map's median speed over this many records around the gap
    direction_sigma: 0.05       # the solve: a step's direction error (radians) against ...
    speed_sigma: 0.2            # ... the relative error of a small map's scale or a joint's length at the prior speed
    max_rotation_deg_per_step: 1.0  # the chained rotations arrive at the main map's within this x the steps (the 1 fps
                                # survey's small maps: 0.2-2.8 deg per step against the truth; 9.3 deg over its 14-step turn)
    min_rotation_deg: 6.0       # ... or this, whichever is more (a short run's 2-5 joints: seed 1's single lost frame
                                # 3.0 deg over 2 joints, its hairpin 5.3 over 5; 2.8 deg a joint seen)
    max_miss: 0.25              # the chain at the prior speed misses the main map's frame by at most this x its length
    max_speed_change: 0.5       # no scale / joint length further than this (relative) from its prior once closed ...
    max_bend_deg: 10.0          # ... and no step turned further than this from its measured direction
    max_turn_deg: 75.0          # consecutive steps change course by at most this, each seen from its first (or its last)
                                # camera (a survey's turn: ~35 deg a step at 1 fps in the world, the heading with it; a
                                # hairpin in one step: 180 in the world, ~0 from the cameras at its end; a flipped
                                # two-view direction ~180 from either, which the lengths alone could absorb)
    unposed_frames: true        # a run may hold frames no map posed (the 1 fps survey seed 1: 23 frames at a turn whose
                                # pairs tracking could not initialise): their steps are SIFT two-view joints, and they
                                # take the chain's poses
    enclosed_max_frames: 30     # a map of up to this many frames whose frames all lie between two consecutive frames of
                                # the main map joins a run as a small map does (a 1 fps survey's low pass, ~1 m above the
                                # seabed: maps of 3-15 frames; one above small_maps.max_frames ended the run at it: seed 0
                                # frames 1095-1395, 7 -> 4 maps). Larger ones are left to place recognition (the check
                                # allows max_rotation_deg_per_step a step: loose over a run of 100 steps); 0: off
    unposed_speed_sigma: 0.05   # ... and the relative error of such a joint's length at the prior speed: nothing else
                                # measures it, and 24 free lengths at speed_sigma absorbed the closure (seed 1's turn:
                                # 0.73-1.21 x the prior, the truth 0.98-1.03; a survey's speed is steady a step apart)

stills:                         # stills mode (vbm/slam/stills/): after tracking, recorded input at <= max_rate_hz of which
                                # tracking's main map posed < min_main_fraction is registered by pycolmap's incremental
                                # mapper from RootSIFT on the illumination-normalised image, sequential pairs verified by
                                # pycolmap; kept (segments, trajectory, map, colmap/) if it poses more frames over all its
                                # models (of >= min_model_size) than tracking over its maps and its largest model is no
                                # smaller than tracking's main map (vbm.slam.stills.mode.choose); then the offline refinement
                                # does not run (COLMAP's BA is it)
  enabled: true
  max_rate_hz: 2.0              # photo-mode stills and low frame rates (1 fps reef survey: 1 map, never runs)
  min_main_fraction: 0.9        # tracking's main map posed at least this fraction of the frames: no SfM
  normalise: true               # SIFT on the grey image over its local mean (frontend.illumination's sigma/offset)
  n_features: 2000              # SIFT keypoints per still at most
  contrast_threshold: 0.02      # OpenCV SIFT's (0.04 default: ~900 keypoints a normalised 640x360 pool still)
  ratio: 0.8                    # Lowe ratio, one-to-one
  neighbours: 8                 # each still matched to this many stills after it in time
  loop_candidates: 6            # plus, per still, this many stills most like it farther apart in time (bag of RootSIFT words);
                                # pool proxy ATE seed 0 / 1: 0 -> 14.7 / -, 3 -> 8.56 / 6.35, 6 -> 6.50 / 4.55 cm (SfM CPU 362 -> 416 s)
  vocabulary_words: 256         # k-means words of that bag, trained on the stills themselves
  vocabulary_sample: 30000      # descriptors sampled (evenly over the stills) to train it
  verify_max_error_px: 4.0      # two-view geometric verification RANSAC threshold (pycolmap's default)
  min_pair_inliers: 15          # verified pairs with fewer inliers are dropped (COLMAP's min_num_matches)
  refuse_uncalibrated: true     # and pairs only a fundamental matrix explains (pycolmap's UNCALIBRATED). Pool proxy by the
                                # ground truth: such pairs with < 50 % of their inliers on the true epipolar geometry 95 of
                                # 161 (seed 1, 0.5 Hz) and 155 of 377 (seed 0, 1 Hz); PLANAR pairs 0 of 318 and 0 of 1186
  max_overlap_misfit: 0.5       # two models of the same stills disagreeing by more (Sim(3) RMS residual, in median
                                # steps between those stills): the one explaining fewer of their matches is refused
  collapse_ratio: 0.3           # a still both this much closer to the points it sees and this much nearer its neighbour than
                                # the model's medians is where the model's scale collapsed: cut out (refused if most of it);
                                # pool proxy seed 1 at 0.5 Hz: collapsed stills <= 0.21 / 0.18, correct ones' depth >= 0.43
  merge: false                  # join models that verified matches link (a Sim(3) from their 3D-3D matches, then COLMAP's
                                # track merging and global BA; kept if the joint model agrees with both parts). Off: on the
                                # pool proxy seed 0 (1 Hz) its two models share 24 such matches (< merge_min_inliers); forced
                                # (8) they join into one of 220 stills at 15.5 cm ATE, where apart they are 5.47 / 3.37 cm
  merge_min_inliers: 30         # 3D-3D matches within the Sim(3)'s inlier threshold needed to try a join
  merge_max_error: 0.05         # that threshold, as a fraction of the larger model's median camera-to-point depth
  init_min_inliers: 50          # COLMAP mapper's initial pair inliers (its default 100)
  abs_pose_min_inliers: 15      # and a next image's PnP inliers (its default 30: pool proxy seed 0 in 2 models, 121 + 98 stills;
                                # 30 avoided the wrong 27-still model of seed 1 at 0.5 Hz in the SfM alone, but registers
                                # 2 of the 12 stills of tests/test_stills.py's synthetic floor)
  min_model_size: 3             # models with fewer stills are discarded
  threads: 2                    # COLMAP's threads

refinement:                     # offline pass after the last frame, for recorded input (vbm track --no-refine skips it)
  enabled: true
  reference_keyframes: 4        # keyframe images kept: a frame is searched for the points of the nearest of them
  reference: first              # search a point from the oldest of them that sees it (first: every observation of a point
                                # measures the same patch) or the nearest in time; reef_lens 450 frames 2.52 vs 2.68 mm ATE,
                                # its --stride 3 (10 fps, not tuned on) 3.71 vs 3.95 mm
  remeasure_keyframes: true     # a keyframe's own observations are measured again from that patch too (tracking's
                                # followed the point frame to frame and drifts off it)
  revisit_keyframes: 6          # a frame is also searched from this many older keyframe images that see most of its view
                                # (a survey's next line, its return to the start: the same place mapped twice, linked);
                                # 0 / 3 / 6: reef_lens 450 frames seed 0 1.33 / 0.88 / 0.87 mm ATE, seed 1 1.54 / 1.43 /
                                # 1.36 mm, sample_data 0.277 / - / 0.267 mm
  revisit_min_points: 30        # ... each with at least this many of its points projecting into the frame
  revisit_every: 0              # ... in every keyframe and every this many other frames (0: as the BA spreads its frames,
                                # every ceil(frames / ba_max_frames)-th); every frame: reef_lens 450 frames seed 0/1
                                # 0.885/1.418 mm ATE, every 3rd 0.883/1.429 mm at 416 vs 1092 keyframe images searched
  revisit_images_mb: 256        # keyframe images kept for that at most (beyond it an even spread of them)
  keyframes_ahead: 1            # of which this many come after the frame (frames wait for them in a queue)
  max_pending_frames: 60        # frames waiting in that queue at most (bounds memory between far-apart keyframes)
  defer_mb: 256                 # a frame outside the global BA (its observations serve its own pose only) is searched
                                # after the pass, beside the BA (solved in the local-BA child on one core), within this
                                # many MB of such frames' images; 0: each in its turn, on the map as it was then
  threads: 2                    # the frames between two keyframes are re-matched by this many threads (the same
                                # results as 1: only a keyframe changes the map, and it waits for them)
  max_points_per_frame: 0       # a non-keyframe searches at most this many points, spread over the ORB grid (0: all)
  search_radius_px: 4.0         # a re-found point must lie this close to its projection
  margin_px: 8.0                # projections nearer the image border are not searched (KLT window)
  klt_levels: 2                 # pyramid levels of keyframe-to-frame KLT (seeded at the projection: motion is small;
                                # 1 did not pull test_refinement's frame poses knocked 2-3 px off back: 7.1 vs 1.4 mm)
  fast_klt_levels: 0            # a non-keyframe is searched with this many levels first (-1: off); again at klt_levels
                                # when its refined pose moves the projections by more than fast_max_shift_px (its tracked
                                # pose was off) or it finds too few. Each level costs about as much per point (the same
                                # window); 1 -> 0, same tracked maps, refinement CPU (1 thread, loaded machine) / ATE:
                                # 1920x1080 survey 7.5, 6.6 -> 6.9, 6.1 s / 0.1877 -> 0.1878 mm, 1280x720 (untuned) 7.7 -> 6.9 s
                                # / 0.2200 -> 0.2198, 640x480 7.3 -> 6.5 s / 0.3675 -> 0.3673, reef_lens 450 frames 18.4,
                                # 17.9 -> 17.4, 15.1 s / 0.6907 -> 0.6930, sample_data 15.6 -> 15.2 s / 1.2785 -> 1.2806 mm
  fast_max_shift_px: 1.0        # (median over its points)
  warp_min_change: 0.03         # a keyframe image is warped into the frame's view (homography of the points' predicted
                                # motion) before KLT when that view is turned or scaled by more than this (||J - I||:
                                # ~1.7°, 3 %): KLT fits a translation only; on the same tracked maps reef_lens 450 frames
                                # 2.92 -> 1.80 mm ATE, housings no-port 320x240 (not tuned on) 14.1 -> 7.7 mm
  warp_central_approximation: true   # ... also for a flat port tracked through its central approximation (depth-range
                                # fit): sample_data 0.224 -> 0.205 mm ATE (1-s RPE 1.60 -> 1.09 %), housings survey
                                # 640x480 seeds 0 1 GoPro depth-range RPE 0.54/0.60 -> 0.44/0.46 %, deep glass
                                # 3.46/2.36 -> 3.45/2.33 % (off before the revisits: sample_data 0.65 -> 0.79 mm then)
  klt_window: 17                # its Lucas-Kanade window (px); 25 gave 3.21 mm ATE on reef_lens 450 frames vs 2.52 (noise σ 3: a wider
                                # window averages noise but spans more depth change between views)
  klt_image: tracking_normalized  # the image that KLT searches: tracking's (CLAHE), raw grey, normalized (raw grey with
                                # its local mean and contrast removed over klt_image_sigma_px; vignetting-proof; needs
                                # frontend.keep_prepared_mb 0) or tracking_normalized (tracking's, so removed: no second
                                # decode). With revisits, tracking -> tracking_normalized (σ 10): reef_lens 450 frames
                                # seed 0 0.872 -> 0.745 mm ATE, seed 1 1.362 -> 0.952 mm (same tracked maps), sample_data
                                # 0.267 -> 0.261 mm (before revisits, tracking -> normalized σ 6: seed 0 1.27 -> 1.07,
                                # seed 1 1.54 -> 1.28, sample_data 0.28 -> 0.31 mm)
  klt_image_sigma_px: 10.0      # normalized, tracking_normalized: the Gaussian scale of that local mean and contrast (px);
                                # reef_lens seed 0/1, sample_data: σ 6 0.749/1.164, 0.254 mm but test_refinement's poses
                                # knocked 2-3 px off stay 7.1 mm off (tracked 2.7 mm: the coarse pyramid levels lose
                                # their texture); σ 16 0.794/1.074, 0.300 mm
  normalize_ahead_mb: 256       # tracking_normalized: frames kept from tracking (frontend.keep_prepared_mb) are
                                # normalised during the frame loop by a low-priority thread (the core it leaves
                                # partly idle), up to this many MB of images; the pass makes the rest. The same
                                # bytes either way (0: all made by the pass)
  new_points: true              # at each keyframe, corners away from its points found in the previous keyframe
                                # (KLT seeded at the local map depth, forward-backward checked) become map points;
                                # reef_lens 450 frames 1.80 -> 1.27 mm ATE (3.9k -> 12.8k points), sample_data 0.22 -> 0.15 mm
  new_points_per_keyframe: 1000 # corners tried per keyframe (Shi-Tomasi)
  new_points_spacing_px: 8.0    # at least this far from the keyframe's points and from each other
  new_points_quality: 0.05      # Shi-Tomasi quality level (of the strongest corner's response); 0.01 let in corners too
                                # weak to move KLT off its seed, which then "confirmed" frame poses knocked 2-3 px off
                                # (test_refinement: 5.3 vs 1.2 mm); reef_lens 1.27 (0.01) vs 1.33 mm, sample_data 0.28 both
  new_points_depth_neighbours: 8  # a corner's depth: the median of this many nearest observed points'
  new_points_klt_levels: 3      # pyramid levels of that search (the depth guess is off by the relief)
  new_points_forward_backward_px: 0.5  # tracked back into the keyframe, a find must land this close to its corner
  new_points_min_parallax_deg: 1.0     # and triangulate with at least this parallax
  all_keyframes: true           # then every point is searched in every keyframe of its map by ORB descriptor (a place
                                # seen again: the next survey line, the return to the start)
  all_keyframes_radius_px: 8.0  # a keypoint this close to the point's projection (px)
  all_keyframes_max_hamming: 50 # ORB descriptor distance at most (of 256 bits)
  all_keyframes_ratio: 0.8      # and below this times the second-best keypoint's
  fuse_px: 1.5                  # a re-found point this close to another point's observation in a keyframe is that point
  outlier_px: 2.0               # after the frame's pose is refined, observations above this are dropped
  retry_radius_factor: 3.0      # a frame with too few finds is searched again this many times wider, then re-located
  min_observations: 15          # a frame with fewer re-found points keeps its tracked pose
  max_stored_frames: 5000       # frames whose observations are kept for the last pose refinement (evenly spread; ~10 MB per 1000)
  ba_max_frames: 150            # non-keyframes in the global BA beside all keyframes (evenly spread; bounds its size)
  ba_frame_observations: 1000   # of each such frame's observations, an even subset of at most this many
  ba_iterations: 3              # Ceres iterations of that BA at most (it starts near the optimum: on basin 300 frames the
                                # cost after 5 iterations is within 1e-7 of 20 iterations, at 7 vs 25 s CPU); 6 -> 3 (the
                                # BA child's CPU / ATE): sample_data 2.81 -> 1.73 s / 0.2034 -> 0.1929 mm, reef_lens 450
                                # frames 2.96 -> 1.86 s / 0.659 -> 0.650 mm, 3840x2160 survey auto 2.13 -> 1.44 s / 0.1263
                                # -> 0.1272 mm (it stopped at 4), 1920x1080 unchanged (stops at 3); 2: 4K 0.1402 mm
  ba_function_tolerance: 1.0e-5 # ... fewer when an iteration changes the cost by less than this fraction (converged: the
                                # 1920x1080 survey's BA changes it by 2e-5, 3e-6, 8e-8 in iterations 3-5, 0.1877 vs
                                # 0.1886 mm ATE stopped after 3 or 4; reef_lens 450 frames still 1e-4 at 6, unchanged)
  ba_dense_max_images: 200      # up to this many images (keyframes + frames) the BA's Schur complement is factored dense,
                                # not sparse (COLMAP: 50): the frames see the same points, so it is dense anyway; same
                                # solution (1e-14), 1920x1080 survey 156 images 2.66 -> 2.29 s CPU, reef_lens 170 3.29 -> 2.65
  huber_px: 2.0                 # Huber loss scale (px)
  ba_outlier_px: 3.0            # keyframe observations above this after the BA are removed
  ba_refraction_passes: 2       # exact refraction: that BA this many times, the corrections taken again at each solution
                                # (housings survey 640x480, seeds 0 1 2, 1 -> 2: deep glass RPE 0.364/0.477/0.473 ->
                                # 0.356/0.457/0.457 %, 30 mm tube 0.357/0.613/0.480 -> 0.348/0.499/0.470 %; +4-16 s CPU)

outputs:
  min_observations: 3           # map_filtered.ply keeps points seen by at least this many keyframes
  sor_neighbors: 20             # statistical outlier removal: neighbours considered
  sor_std_ratio: 2.0            # and the distance threshold in standard deviations
  colmap_images: true           # write colmap/images/: each keyframe undistorted to the PINHOLE camera of
                                # colmap/cameras.txt, so COLMAP / OpenMVS can densify the export as it is
                                # (file inputs only; --no-colmap-images skips it): written while tracking by a
                                # low-priority thread from the decoded frames, the rest by one more decode pass
  colmap_images_queue: 8        # keyframe frames waiting for that thread at most (memory: 25 MB each at 4K); more
                                # are left to the decode pass
  colmap_images_defer_mb: 256   # with the refinement on, keyframe frames up to this much memory wait for it (written
                                # beside its BA, not in the frame loop: AQUALOC 3.4 ms/frame of the loop's CPU); the
                                # rest are written while tracking as without it (1080p: 41 frames, 4K: 10)

loop_closing:
  enabled: true                 # detect loops / older map segments at keyframes
  candidates: 3                 # keyframes proposed by place recognition
  min_score: 0.05               # and their bag-of-words score at least this (besides beating the covisible ones)
  proximity_candidates: 2       # plus the nearest keyframes by tracked pose (revisits from a side-step)
  proximity_radius: 0.5         # camera centres closer than this x the scene depth
  proximity_max_angle_deg: 30   # and optical axes within this angle
  time_candidates: 2            # plus the keyframes of other maps nearest in time (a new map starts where the old one was lost)
  time_window_s: 10.0           # within this many seconds
  min_keyframe_gap: 20          # keyframes this close in id are never loops
  min_keyframes_between_loops: 10  # after a correction, wait this many keyframes before the next
  match_ratio: 0.8              # Lowe ratio for descriptor matching between the two keyframes
  max_hamming: 64               # descriptor distance accepted
  ransac_iterations: 200        # Sim(3) RANSAC iterations
  sim3_check: 3d                # during tracking: Sim(3) inliers by the 3D distance of the two copies of a point, or
                                # reprojection (into both keyframes, ORB-SLAM's Sim3Solver; its Umeyama refit weighs
                                # depth errors: an untuned 1 fps render's loops 52 -> 88 mm ATE with it)
  final_sim3_check: reprojection   # the final pass over map pairs (the 3D test refused most true revisits at 1 fps)
  sim3_px: 3.0                  # inlier threshold (px): reprojection error, or the 3D distance as a tolerance at its depth
  min_inliers: 40               # point pairs supporting the Sim(3)
  min_initial_inliers: 15       # fewer from descriptor matching alone: no loop; else grow by projection
  projection_window: 5          # loop keyframe + this many covisible ones: points projected into the current keyframe
  projection_radius_px: 10.0    # search window around each projection
  projection_ratio: 0.9         # best / second-best Hamming ratio in that search
  ba_iterations: 15             # global BA iterations right after a correction
  final_merge: true             # at the end, try every remaining pair of maps (newer into older) by place recognition
  final_candidates: 10          # keyframes of the older map proposed by place recognition per keyframe there
  pnp_merge: true               # a final-pass candidate the 3D-3D check refuses: the newer map's keyframe located in the
                                # older map by PnP (all its keypoints against the points the candidate shows), the scale
                                # from both maps' depths there (relocalization.bridge's checks); 1 fps maps share too few
                                # keypoints mapped by both for 3D-3D matches (vbm.slam.loop_closing.locate_keyframe)
  pnp_min_inliers: 20           # PnP-RANSAC inliers among the descriptor matches to go on
  pnp_min_inliers_grown: 40     # inliers after the projection search of the candidate's local map to merge (1 fps
                                # survey seed 2: true overlaps 48-145, none of ~9,700 other candidates reached 20)
  final_standardised: true      # ranked by the score over the candidate's typical score against other maps (its mean and
                                # spread): 1 fps reef survey seed 0, return line's true overlaps ranked 22-62nd -> 0-8th
  pose_graph:                   # essential-graph optimisation of the keyframes' Sim(3) before the global BA
    enabled: true               # false: only spread the loop's Sim(3) along the keyframes since the loop end
    min_shared: 100             # covisibility edges need this many shared points (ORB-SLAM's 100)
    loop_window: 5              # loop edges: the current and loop keyframes with this many covisible ones each
    iterations: 20              # Levenberg-Marquardt iterations (it stops earlier when the cost settles)
