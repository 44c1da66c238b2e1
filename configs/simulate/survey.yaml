# `vbm simulate survey`: an AUV lawn-mower survey of a rugged reef at 1-3 m altitude, long enough
# (> 3 min) and crossing its own track so that loop closure and drift can be measured. A downward
# flat-port camera, sunlit clear water at ~6 m depth, marine snow. World frame: reef corner,
# x along the track lines, y across them, z up (metres).
scenario: survey
fps: 15                      # a typical AUV machine-vision frame rate
water_depth: 6.0             # m, mean seabed to surface
start_epoch: 1593590400

camera:
  lens:
    model: opencv
    width: 640
    height: 480
    hfov_deg: 70             # in air; about 54° in water behind the flat port
    k1: -0.06
    k2: 0.01
    p1: 0.0
    p2: 0.0
    k3: 0.0
  housing:
    normal: [0.0, 0.0, 1.0]
    distance: 0.015          # m, lens centre -> inner port (a deep-rated housing)
    thickness: 0.012         # m, acrylic port
    n_air: 1.0
    n_glass: acrylic
    n_water: sea             # 1.340

water: clear                 # sunlit reef; `coastal` and `turbid` are in water.yaml
light:
  E0: [1.0, 1.0, 1.0]        # daylight just below the surface
  ambient: 0.35

sensor:
  full_well: 10000
  read_noise: 5.0
  exposure: auto
  ae_target: 0.80
  ae_percentile: 99.0
  vignetting: 0.7
  blur_sigma_px: 0.6
  awb_strength: 0.6          # the camera's auto white balance removes part of the blue-green cast

render:
  lod_bias: 0.0
  motion_blur_subframes: 1   # 0.5 m/s × 4 ms is < 1 px of blur at 2 m; set 3 to render it
  exposure_time_s: 0.004
  marine_snow:               # particles drifting in the water between camera and reef
    density: 300             # per m³
    cell: 0.25               # m, hashing grid for reproducible particles
    size: 0.0012             # m
    brightness: 2.5          # relative to the veiling light
    defocus: 0.4
    min_range: 0.08          # m
    max_range: 1.2           # m
    sink_speed: 0.01         # m/s
  timestamp_overlay: true

terrain:
  size_m: [26.0, 12.0]       # x, y
  resolution_m: 0.05         # height-field step (~250 k triangles)
  relief_m: 0.35             # rms of the large-scale relief
  relief_min_wavelength_m: 0.6
  roughness_m: 0.03          # rms fine roughness
  roughness_max_wavelength_m: 0.5
  coral_heads: {count: 70, radius_m: [0.25, 0.8], height_m: [0.2, 0.7]}

texture:
  texel_m: 0.005             # 5200 × 2400 texels over the reef (3 mm pixels at 2 m: slightly soft)
  hollow_scale_m: 1.5        # highs/hollows are relative to a local mean over this size
  rock_above_m: -0.04        # rock where the seabed is above its local mean minus this (m)
  mask_noise_m: 0.05
  weed_threshold: 0.7        # weed patches where a smooth random field exceeds this (std units)
  weed_tile_m: 2.0
  sand: {colour: [0.46, 0.41, 0.30], ripple_m: 0.12, pebbles_per_m2: 80, pebble_radius_m: [0.01, 0.05],
         detail_contrast: 0.2}
  rock: {colour: [0.34, 0.30, 0.27], cell_m: 0.3,
         encrusting: [{colour: [0.62, 0.28, 0.33], cover: 0.18}, {colour: [0.58, 0.50, 0.15], cover: 0.10},
                      {colour: [0.35, 0.22, 0.40], cover: 0.06}]}
  weed: {blades_per_m2: 900, blade_length_m: [0.05, 0.25], blade_width_m: 0.012}

markers:                     # reference targets on the seabed
  dictionary: DICT_4X4_50
  size: 0.20                 # m
  border_modules: 1
  module_px: 16
  thickness: 0.003
  black: 0.04
  white: 0.75
  items:
    - {id: 10, position: [3.0, 1.5], yaw: 0}
    - {id: 11, position: [21.0, 4.5], yaw: 45}
    - {id: 12, position: [12.0, 7.5], yaw: 10}
    - {id: 13, position: [12.5, 3.0], yaw: -20}
charuco:
  squares: [5, 4]
  square: 0.10               # m
  marker: 0.075              # m
  dictionary: DICT_4X4_50    # ids 0-9 (free markers use 10+)
  position: [6.0, 3.0]
  yaw: 0
  margin_squares: 0.5
  square_px: 48

motion:
  type: lawnmower
  speed: 0.45                # m/s
  altitude_m: [1.2, 2.8]     # altitude band above the low-passed seabed (slow sinusoid)
  altitude_period_s: 70
  follow_window_m: 3.0       # terrain-following low-pass length
  turn_radius_m: 1.2
  tilt_deg: 2.0              # rms roll/pitch wobble
  band_hz: [0.05, 0.4]
  lines: {y0: 1.5, spacing: 1.5, count: 5, x_range: [2.0, 22.0]}
  then:                      # after the last line: cross back over all lines, then along the first
    - [12.0, 7.5]
    - [12.5, 0.8]
    - [6.0, 1.5]

calib:
  board: {squares: [9, 6], square: 0.06}   # 8 × 5 inner corners, 60 mm squares
  water:
    count: 20
    distance_m: [0.4, 1.5]
    max_tilt_deg: 40
    max_roll_deg: 30
    background_m: 3.0
  air:
    count: 12
    distance_m: [0.4, 1.5]
    max_tilt_deg: 40
    max_roll_deg: 30
  image_format: png
  margin_px: 6               # every board corner at least this far inside the image
  min_square_px: 9           # views where a square looks smaller are not kept (detectors miss them)
  board_black: 0.03
  board_white: 0.82
  square_px: 40

video:
  fourcc: mp4v
