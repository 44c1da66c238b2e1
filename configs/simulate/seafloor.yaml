# `vbm simulate seafloor`: the verification experiment of seed 000 (Okada et al., 3D SLAM for AUV
# by Real-Time 3-D Perception): a stereo rig on a robot manipulator, 800 mm above a cloth printed
# like the seabed, in a water tank. Both cameras f = 4.2 mm, 5.365 µm pixels (f = 782.9 px), toed
# in by 14°, 323.4 mm apart. Background A: the rig moves 250 mm +x, 150 mm +y, 250 mm -x,
# 150 mm -y; background B: it turns -20° then +40° about z without moving (`background: B`, or
# `vbm simulate seafloor_b`). World frame = the paper's Σ_W: the rig (hand) frame at the start,
# x right, y down the image, z towards the cloth. video.mp4 is the left camera, right.mp4 the right;
# ground_truth.csv is the left camera's T_wc, ground_truth_rig.csv the rig centre Σ_H.
scenario: seafloor
fps: 30                      # video rate of the paper's system (33 ms per GA cycle)
background: A                # A (translation square) or B (rotation about z)
water_depth: 1.2             # m, cloth to water surface (a test tank)
start_epoch: 1546300800

camera:                      # both cameras (right_camera: may override)
  lens:
    model: opencv
    width: 640               # the paper does not give the image size; VGA as its 640x480-era cameras
    height: 480
    focal_mm: 4.2            # f = 4.2 mm / 5.365 µm = 782.9 px
    pixel_um: 5.365
    k1: -0.02                # a small 4.2 mm CCTV lens: slight barrel distortion
    k2: 0.0
    p1: 0.0
    p2: 0.0
    k3: 0.0
  housing:                   # each camera in its own flat-port housing
    normal: [0.0, 0.0, 1.0]
    distance: 0.012          # m, lens centre -> inner window
    thickness: 0.005         # m, acrylic window
    n_air: 1.0
    n_glass: acrylic
    n_water: fresh

rig:
  baseline: 0.3234           # m, between the projection centres
  toe_in_deg: 14             # each camera turned inwards about its y axis
  height: 0.8                # m, rig centre above the cloth
  yaw_deg: 0

water: clear                 # preset of water.yaml (a clean test tank)
light:
  E0: [1.0, 1.0, 0.95]       # lab lights above the tank
  ambient: 0.5

sensor:
  full_well: 8000            # electrons (5.4 µm CCD pixel)
  read_noise: 8.0
  exposure: auto
  ae_target: 0.80
  ae_percentile: 99.5
  vignetting: 0.5
  blur_sigma_px: 0.6

render:
  lod_bias: 0.0
  motion_blur_subframes: 1
  exposure_time_s: 0.01
  marine_snow: false
  timestamp_overlay: false

cloth:
  size_m: [1.8, 1.4]         # cloth extent (x, y), m — covers both views over the whole motion
  centre_m: [0.125, -0.075]  # seabed-frame centre of the cloth (the rig starts over the origin)
  resolution_m: 0.006        # height-field step, m
  wrinkle_m: 0.002           # rms height of the cloth's wrinkles, m
  wrinkle_wavelength_m: 0.06 # shortest wrinkle wavelength, m

tank_floor_texture: {kind: pool_tiles, texel_m: 0.002, tile_m: 0.1, colour: [0.55, 0.60, 0.62]}

backgrounds:
  A:
    texture: {kind: cloth, motif: mix, texel_m: 0.0006, weave_m: 0.0015, weave_contrast: 0.05,
              patch_m: 0.25,
              sand: {colour: [0.45, 0.38, 0.26], pebbles_per_m2: 1500, pebble_radius_m: [0.002, 0.012]},
              rock: {colour: [0.30, 0.27, 0.24], cell_m: 0.08},
              weed: {blades_per_m2: 3000, blade_length_m: [0.03, 0.12], blade_width_m: 0.004}}
    objects:                 # toy marine life on the cloth (seabed frame, m)
      - {type: sphere, position: [0.05, 0.10], radius: 0.04, squash: 0.35,
         texture: {kind: plastic, colour: [0.80, 0.30, 0.05], pattern: dots, pattern_m: 0.012,
                   pattern_colour: [0.9, 0.8, 0.5]}}
      - {type: cylinder, position: [0.30, -0.12], radius: 0.03, height: 0.05,
         texture: {kind: plastic, colour: [0.70, 0.20, 0.45], pattern: speckle, pattern_m: 0.006}}
    motion:
      start_dwell: 1.0       # s, still before the first move
      end_dwell: 1.0
      segments:              # body-frame moves, minimum-jerk profiles
        - {move: [0.25, 0.0, 0.0], duration: 5.0, dwell: 1.0}
        - {move: [0.0, 0.15, 0.0], duration: 3.0, dwell: 1.0}
        - {move: [-0.25, 0.0, 0.0], duration: 5.0, dwell: 1.0}
        - {move: [0.0, -0.15, 0.0], duration: 3.0, dwell: 0.0}
  B:
    texture: {kind: cloth, motif: rock, texel_m: 0.0006, weave_m: 0.0015, weave_contrast: 0.05,
              colour: [0.32, 0.28, 0.24], cell_m: 0.12,
              encrusting: [{colour: [0.65, 0.25, 0.30], cover: 0.18}, {colour: [0.60, 0.50, 0.10], cover: 0.10},
                           {colour: [0.15, 0.35, 0.12], cover: 0.10}]}
    objects:
      - {type: sphere, position: [-0.10, 0.05], radius: 0.05, squash: 0.3,
         texture: {kind: plastic, colour: [0.85, 0.75, 0.10], pattern: stripes, pattern_m: 0.015}}
      - {type: box, position: [0.12, -0.10], yaw: 30, size: [0.06, 0.04, 0.03],
         texture: {kind: plastic, colour: [0.10, 0.30, 0.70], pattern: dots, pattern_m: 0.01}}
    motion:
      start_dwell: 1.0
      end_dwell: 1.0
      segments:
        - {rotate_deg: -20, duration: 4.0, dwell: 1.0}
        - {rotate_deg: 40, duration: 8.0, dwell: 0.0}

calib:                       # stereo pairs: calib/water/left/*.png + right/*.png
  board: {squares: [10, 7], square: 0.04}   # 9 × 6 inner corners, 40 mm squares
  water:
    count: 20
    distance_m: [0.5, 1.5]   # the board must be inside both views of the toed-in pair
    max_tilt_deg: 40
    max_roll_deg: 25
    background_m: 2.5
  air:
    count: 12
    distance_m: [0.5, 1.5]
    max_tilt_deg: 40
    max_roll_deg: 25
  image_format: png
  margin_px: 6               # every board corner at least this far inside the image
  min_square_px: 9           # views where a square looks smaller are not kept (detectors miss them)
  board_black: 0.03
  board_white: 0.82
  square_px: 40

video:
  fourcc: mp4v
