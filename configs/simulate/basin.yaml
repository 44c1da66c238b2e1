# `vbm simulate basin`: the controlled experiment of seed 001 (Controlled experiment of underwater
# vision-based mapping): a 28 × 68 cm basin floor under 18 cm of water with toy-like objects, a
# slope, ArUco markers and an 11×7-square 19.8 mm checkerboard; a 640×480, 75° webcam at 30 fps
# in a plastic box housing ~1 cm under the surface, moved by hand. World frame: origin at a floor
# corner, x along the 68 cm side, y along the 28 cm side, z up; metres.
scenario: basin
fps: 30                      # webcam frame rate (PS3 Eye at 640×480)
duration_s: 60               # length of the dive video (--frames N renders the first N frames)
start_epoch: 1561970400      # burn-in clock start (2019-07-01 08:40 UTC), only used by the overlay

camera:
  lens:
    model: opencv
    width: 640
    height: 480
    hfov_deg: 75             # horizontal field of view in air (PS3 Eye, "blue dot" setting)
    k1: -0.10                # mild barrel distortion of a wide webcam lens
    k2: 0.02
    p1: 0.0
    p2: 0.0
    k3: 0.0
  housing:                   # a plastic box: flat acrylic window
    normal: [0.0, 0.0, 1.0]  # window square to the optical axis
    distance: 0.008          # m, lens projection centre -> inner window surface
    thickness: 0.003         # m, acrylic sheet
    n_air: 1.0
    n_glass: acrylic         # 1.49
    n_water: fresh           # 1.333

water: tap                   # preset of water.yaml
light:
  E0: [1.0, 0.98, 0.92]      # room light just below the surface (warm white), relative units
  ambient: 0.45              # diffuse fraction reaching surfaces that do not face up

sensor:
  full_well: 4000            # electrons at saturation (small 6 µm webcam pixel)
  read_noise: 6.0            # electrons rms
  exposure: auto             # set from the first frame, then locked
  ae_target: 0.80            # fraction of full well reached by ...
  ae_percentile: 99.5        # ... this percentile of the luminance
  vignetting: 0.6            # fraction of the cos^4 natural vignetting of the lens
  blur_sigma_px: 0.55        # optical blur (Gaussian sigma, px): lens + window, anti-aliases edges

render:
  lod_bias: 0.0              # mip level bias (+: blurrier textures, -: sharper/aliased)
  motion_blur_subframes: 1   # >1: average this many poses over the exposure time
  exposure_time_s: 0.016     # shutter time for motion blur
  marine_snow: false
  timestamp_overlay: false   # burn the webcam clock into the bottom-left corner

basin:
  length: 0.68               # m, x
  width: 0.28                # m, y
  water_depth: 0.18          # m, floor to surface
  wall_height: 0.22          # m
  floor_resolution: 0.002    # m, height-field grid step (~96 k triangles; scene.ply ~2 MB)
  relief_m: 0.0015           # rms height of the sand relief, m
  relief_wavelength_m: 0.03  # shortest relief wavelength, m
  plate_clearance_m: 0.012   # the relief fades to flat within this distance of markers and the board
  # Floor: sand. For a repetitive floor that stresses matching use e.g.
  #   floor_texture: {kind: pool_tiles, texel_m: 0.0005, tile_m: 0.025, colour: [0.35, 0.55, 0.65]}
  floor_texture: {kind: sand, texel_m: 0.00025, colour: [0.42, 0.36, 0.26], ripple_m: 0.04,
                  detail_contrast: 0.22, grain_contrast: 0.15, pebbles_per_m2: 6000,
                  pebble_radius_m: [0.0006, 0.004],
                  pebble_colours: [[0.30, 0.27, 0.23], [0.12, 0.11, 0.10], [0.50, 0.44, 0.36],
                                   [0.24, 0.17, 0.12], [0.60, 0.57, 0.52]]}
  wall_texture: {kind: plastic, texel_m: 0.001, colour: [0.70, 0.72, 0.72], pattern: speckle,
                 pattern_colour: [0.55, 0.58, 0.60], pattern_m: 0.01}
  slope:                     # a ramp across the basin: flat floor until x0, rising to `height` at x1
    x0: 0.50
    x1: 0.64
    height: 0.05
  pebbles:                   # half-buried stones scattered on the floor
    count: 16
    radius_m: [0.005, 0.013]
    textures:                # one is picked at random per stone
      - {kind: plastic, texel_m: 0.0003, colour: [0.30, 0.28, 0.25], pattern: speckle,
         pattern_colour: [0.45, 0.43, 0.40], pattern_m: 0.002}
      - {kind: plastic, texel_m: 0.0003, colour: [0.14, 0.13, 0.12], pattern: speckle,
         pattern_colour: [0.30, 0.28, 0.26], pattern_m: 0.0015}
      - {kind: plastic, texel_m: 0.0003, colour: [0.45, 0.36, 0.26], pattern: speckle,
         pattern_colour: [0.25, 0.20, 0.15], pattern_m: 0.002}
    keep_out_m: 0.01         # distance kept from markers, the board and toys

objects:                     # toys on the floor: position [x, y] m, yaw deg, sizes m
  - {type: box, position: [0.300, 0.140], yaw: 20, size: [0.032, 0.016, 0.0115],
     texture: {kind: plastic, colour: [0.60, 0.04, 0.03], pattern: dots, pattern_m: 0.008}}
  - {type: sphere, position: [0.345, 0.085], radius: 0.016,
     texture: {kind: plastic, colour: [0.75, 0.55, 0.02], pattern: dots, pattern_m: 0.006,
               pattern_colour: [0.05, 0.15, 0.50]}}
  - {type: cylinder, position: [0.360, 0.205], radius: 0.018, height: 0.035,
     texture: {kind: plastic, colour: [0.05, 0.15, 0.55], pattern: stripes, pattern_m: 0.008}}
  - {type: cone, position: [0.440, 0.100], radius: 0.016, top_radius: 0.004, height: 0.03,
     texture: {kind: plastic, colour: [0.08, 0.45, 0.10], pattern: speckle, pattern_m: 0.004}}
  - {type: box, position: [0.455, 0.200], yaw: -35, size: [0.04, 0.03, 0.022],
     texture: {kind: plastic, colour: [0.80, 0.30, 0.03], pattern: stripes, pattern_m: 0.01,
               pattern_colour: [0.9, 0.9, 0.85]}}
  - {type: sphere, position: [0.260, 0.240], radius: 0.012, squash: 0.5,
     texture: {kind: plastic, colour: [0.85, 0.80, 0.70], pattern: speckle, pattern_m: 0.003,
               pattern_colour: [0.45, 0.25, 0.12]}}
  - {type: cylinder, position: [0.400, 0.155], radius: 0.011, height: 0.05,
     texture: {kind: plastic, colour: [0.55, 0.05, 0.40], pattern: dots, pattern_m: 0.006}}

markers:
  dictionary: DICT_4X4_50
  size: 0.04                 # m, side of the black square
  border_modules: 1          # white quiet zone around the black square, in marker modules
  module_px: 24              # texels per module of the marker texture
  thickness: 0.0008          # m, laminated card lying on the floor
  black: 0.04                # albedo of the ink
  white: 0.80                # albedo of the paper
  items:                     # id, centre [x, y] (m), yaw (deg); markers on the slope follow its plane
    - {id: 0, position: [0.130, 0.036], yaw: 0}
    - {id: 1, position: [0.290, 0.045], yaw: 10}
    - {id: 2, position: [0.300, 0.225], yaw: -5}
    - {id: 3, position: [0.405, 0.060], yaw: 30}
    - {id: 4, position: [0.415, 0.240], yaw: 0}
    - {id: 5, position: [0.480, 0.145], yaw: 90}
    - {id: 6, position: [0.575, 0.075], yaw: 0}
    - {id: 7, position: [0.585, 0.205], yaw: 15}

checkerboard:
  squares: [11, 7]           # squares along x, y (10 × 6 inner corners)
  square: 0.0198             # m
  margin_squares: 0.5        # white margin around the pattern, in squares
  square_px: 48              # texels per square
  position: [0.134, 0.150]   # m, centre of the pattern
  yaw: 0                     # deg
  thickness: 0.001           # m, a laminated sheet
  black: 0.03
  white: 0.82

motion:
  type: handheld
  # Camera centre waypoints [x, y, z] (m), visited at constant average speed over the duration;
  # z ~ 1 cm under the 0.18 m surface. Starts among the toys, climbs the slope, passes the checkerboard.
  waypoints:
    - [0.300, 0.130, 0.170]
    - [0.380, 0.150, 0.169]
    - [0.460, 0.130, 0.170]
    - [0.540, 0.150, 0.171]
    - [0.580, 0.140, 0.171]
    - [0.500, 0.170, 0.170]
    - [0.400, 0.120, 0.169]
    - [0.300, 0.160, 0.170]
    - [0.200, 0.130, 0.168]
    - [0.130, 0.150, 0.170]
    - [0.200, 0.110, 0.169]
    - [0.320, 0.170, 0.170]
    - [0.450, 0.120, 0.170]
    - [0.350, 0.140, 0.170]
  pos_jitter_m: 0.006        # rms hand sway of the position
  tilt_deg: 7.0              # rms tilt (roll/pitch) of the hand
  yaw_deg: 12.0              # rms yaw wander
  band_hz: [0.05, 0.6]       # frequency band of the sway
  start_yaw_deg: 0

calib:                       # checkerboard images for `vbm calibrate`
  water:
    count: 20
    distance_m: [0.2, 1.5]   # board centre distance range, sampled log-uniformly
    max_tilt_deg: 45         # board tilt relative to fronto-parallel
    max_roll_deg: 30
    background_m: 2.0        # pool-tile wall behind the board
  air:
    count: 16
    distance_m: [0.2, 1.5]
    max_tilt_deg: 45
    max_roll_deg: 30
  image_format: jpg          # jpg (webcam-like, ~70 kB) or png (lossless, ~500 kB with sensor noise)
  jpeg_quality: 95
  margin_px: 6               # every board corner at least this far inside the image
  min_square_px: 9           # views where a square looks smaller are not kept (detectors miss them)
  board_black: 0.03
  board_white: 0.82
  square_px: 48

video:
  fourcc: mp4v               # MPEG-4 Part 2: the only mp4 encoder in opencv-python's FFmpeg build
