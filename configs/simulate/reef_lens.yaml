# `vbm simulate reef_lens`: a scene the tracker was not tuned on — a short reef survey with a bare
# lens (no port: a dome or an in-water lens), real barrel distortion, a noisy, vignetted sensor.
# 640×480, f = 460 px (≈ 70° horizontal), k1 = −0.08 (opencv model), σ ≈ 3 grey levels of noise,
# 35 % of the light lost in the image corners; 1.6 m above a reef, an 8 m lawn-mower (two lines
# 1 m apart) that returns to where it began. World frame: reef corner, x along the lines, y
# across, z up (metres).
scenario: survey
fps: 30                      # a consumer action camera's video rate
water_depth: 5.0             # m, mean seabed to surface
start_epoch: 1600000000

camera:
  lens:
    model: opencv
    width: 640
    height: 480
    fx: 460.0                # px
    fy: 460.0
    k1: -0.08                # barrel distortion of a wide action-camera lens
    k2: 0.0
    p1: 0.0
    p2: 0.0
    k3: 0.0
  housing: null              # no port: the lens looks straight into the water

water: clear
light:
  E0: [1.0, 1.0, 1.0]        # daylight just below the surface
  ambient: 0.35

sensor:
  full_well: 60000           # electrons: shot noise stays small (≈ 1 grey level at mid grey) ...
  read_noise: 5.0
  noise_dn: 3.0              # ... the 3 grey levels of noise are the signal-independent floor
  exposure: auto
  ae_target: 0.80
  ae_percentile: 99.0
  vignetting: 0.5            # (overridden by vignetting_corner)
  vignetting_corner: 0.35    # 35 % darker in the image corners
  blur_sigma_px: 0.6
  awb_strength: 0.6

render:
  lod_bias: 0.0
  motion_blur_subframes: 1
  exposure_time_s: 0.004
  marine_snow: false
  timestamp_overlay: false

terrain:
  size_m: [8.0, 5.0]         # x, y
  resolution_m: 0.04         # height-field step
  relief_m: 0.25             # rms of the large-scale relief
  relief_min_wavelength_m: 0.6
  roughness_m: 0.03          # rms fine roughness
  roughness_max_wavelength_m: 0.5
  coral_heads: {count: 10, radius_m: [0.2, 0.6], height_m: [0.15, 0.45]}

texture:
  texel_m: 0.004             # 2000 × 1250 texels (3.5 mm pixels at 1.6 m)
  hollow_scale_m: 1.5
  rock_above_m: -0.04
  mask_noise_m: 0.05
  weed_threshold: 0.8
  weed_tile_m: 2.0
  sand: {colour: [0.48, 0.42, 0.31], ripple_m: 0.10, pebbles_per_m2: 60, pebble_radius_m: [0.01, 0.04],
         detail_contrast: 0.2}
  rock: {colour: [0.33, 0.30, 0.27], cell_m: 0.25,
         encrusting: [{colour: [0.60, 0.30, 0.35], cover: 0.15}, {colour: [0.55, 0.52, 0.20], cover: 0.12},
                      {colour: [0.30, 0.25, 0.42], cover: 0.05}]}
  weed: {blades_per_m2: 700, blade_length_m: [0.05, 0.20], blade_width_m: 0.010}

markers: {items: []}         # no targets: accuracy is measured against the exact poses

motion:
  type: lawnmower
  speed: 0.52                # m/s: the 8 m loop in ≈ 15 s (450 frames)
  altitude_m: [1.6, 1.6]     # constant altitude above the low-passed seabed
  altitude_period_s: 60
  follow_window_m: 3.0
  turn_radius_m: 0.4
  tilt_deg: 2.0              # rms roll/pitch wobble
  band_hz: [0.05, 0.4]
  lines: {y0: 2.0, spacing: 1.0, count: 2, x_range: [2.5, 5.75]}
  then:                      # back across to the start: the path revisits where it began
    - [2.5, 2.0]

video:
  fourcc: mp4v
