# `vbm simulate pool`: a diver's still camera over an outdoor swimming pool on a sunny day — the
# kind of sequence issue 14's held-out pool test is (~1 Hz photo-mode stills, 640×360, JPEG, no
# EXIF). What makes it hard, and is here: a floor of identical square tiles with grout lines
# (repetitive texture: ORB, BoW and KLT ambiguity, aliasing), moving caustics (sunlight focused by
# the surface waves: bright nets that change completely between stills 1 s apart, not on the
# floor's texture), dark lane lines, a hand-held camera with varying pitch, roll and 0.5-2 m
# altitude, auto-exposure metered on every still, motion blur, JPEG compression.
# World frame: a floor corner, x along the pool, y across it, z up (metres); floor at z = 0.
scenario: pool
fps: 1                       # photo-mode stills, one a second (track with `--fps 1`)
duration_s: 220              # 220 stills, as the held-out sequence
start_epoch: 1656670000

camera:
  lens:
    model: opencv
    width: 640
    height: 360
    hfov_deg: 85             # a compact camera's wide end, in air; ~62° in water behind the flat port
    k1: -0.12
    k2: 0.01
    p1: 0.0
    p2: 0.0
    k3: 0.0
  housing:                   # a consumer housing: thin flat window close to the lens
    normal: [0.0, 0.0, 1.0]
    distance: 0.010
    thickness: 0.006
    n_air: 1.0
    n_glass: acrylic
    n_water: fresh

water: tap                   # filtered, chlorinated pool water: almost no particles
light:
  E0: [1.0, 1.0, 0.97]       # sunlight just below the surface
  ambient: 0.4               # sky light; the other 60 % is the sun, focused into the caustics

sensor:
  full_well: 6000            # a small compact-camera pixel
  read_noise: 4.0
  exposure: auto
  ae_lock: false             # a still camera meters every shot: the caustics make it change
  ae_target: 0.85
  ae_percentile: 98.0
  vignetting: 0.6
  blur_sigma_px: 0.7
  awb_strength: 0.5

render:
  lod_bias: 0.0
  motion_blur_subframes: 3   # 1/60 s hand-held: ~1-3 px of blur from the diver's sway
  exposure_time_s: 0.0167
  marine_snow: false
  timestamp_overlay: false
  caustics:                  # vbm/simulate/caustics.py: refraction of the sun by a wave height field
    tile_m: 2.0              # the pattern repeats every 2 m (FFT synthesis)
    grid: 384                # 5 mm cells
    wavelength_m: [0.1, 0.8] # wind ripples on an outdoor pool
    rms_slope: 0.025         # per axis; with 2 m of water: nets of ~10-25 cm cells, floor brightness p95/p5 ~2.7
                             # (0.04: ~4, harsher than the held-out clip COLMAP registered whole: there SIFT
                             # ratio matching between consecutive stills is 0-6 % right on this floor)
    sun_zenith_deg: 25
    n_water: 1.333

stills: {format: jpg, jpeg_quality: 85, prefix: IMG_}   # stills/IMG_0000.jpg ..., no EXIF

pool:
  size_m: [10.0, 5.0]        # the part of the pool the diver covers
  water_depth: 2.0           # m, floor to surface
  wall_height: 2.3
  floor_texture: {kind: pool_tiles, texel_m: 0.0025, tile_m: 0.125, grout_m: 0.004,
                  colour: [0.55, 0.70, 0.76], grout_colour: [0.42, 0.45, 0.44], tile_variation: 0.05,
                  mottle: 0.12, grime: 0.10, debris_per_m2: 0.5,
                  lanes: [{y_m: 1.25, x_m: [1.0, 9.0], width_m: 0.25, t_bar_m: 1.0, colour: [0.04, 0.06, 0.14]},
                          {y_m: 3.75, x_m: [1.0, 9.0], width_m: 0.25, t_bar_m: 1.0, colour: [0.04, 0.06, 0.14]}]}
  wall_texture: {kind: pool_tiles, texel_m: 0.004, tile_m: 0.125, grout_m: 0.005,
                 colour: [0.62, 0.76, 0.80], grout_colour: [0.45, 0.48, 0.47], tile_variation: 0.04}

motion:
  type: handheld
  # A diver's swim over the floor: [x, y, altitude] (m), visited at constant average speed
  # (~32 m in 220 s, 0.15 m/s), diving to 0.6 m and rising to 2 m.
  waypoints:
    - [1.5, 1.2, 1.0]
    - [4.0, 1.2, 0.6]
    - [6.5, 1.3, 1.2]
    - [8.5, 1.2, 1.6]
    - [8.8, 2.0, 1.8]
    - [8.5, 2.6, 1.5]
    - [6.0, 2.5, 0.8]
    - [3.5, 2.6, 0.6]
    - [1.5, 2.5, 1.2]
    - [1.2, 3.2, 1.6]
    - [1.5, 3.9, 1.8]
    - [4.0, 3.8, 1.4]
    - [6.5, 3.8, 1.0]
    - [8.5, 3.9, 1.5]
    - [8.0, 3.0, 2.0]
    - [5.0, 2.0, 1.5]
    - [2.0, 1.5, 1.1]
  pos_jitter_m: 0.08         # the diver's bob and sway
  tilt_deg: 8.0              # rms pitch/roll of a hand-held camera
  yaw_deg: 15.0              # rms heading wander
  band_hz: [0.02, 0.3]
  start_yaw_deg: 0

video:
  fourcc: mp4v

orthophoto: {gsd_m: 0.005}   # the true orthophoto at 5 mm (the floor is 2000 × 1000 px)
