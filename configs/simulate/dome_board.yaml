# `vbm simulate dome_board`: hard calibration images as real underwater footage has them — an
# 8×6-inner-corner (9×7-square) chessboard of 30 mm squares printed on paper, taped with grey
# tape strips to a larger dark plate, held by hand (fingers over part of the pattern), often
# running out of the image, seen through a dome port (a central camera: strong barrel
# distortion, k1 = -0.38) at 1440×1080 in hazy water with backscatter and a soft optical blur.
# Only calib/water is meant to be used; the video is the basin's (render one frame: --frames 1).
extends: basin

camera:
  lens:
    model: opencv
    width: 1440
    height: 1080
    hfov_deg: 60             # fx = 1247 px: the dome keeps the lens's in-air focal length
    k1: -0.38                # strong barrel distortion of a wide lens behind a dome
    k2: 0.14
    p1: 0.0
    p2: 0.0
    k3: -0.02
  housing: null              # a dome port centred on the lens: no refraction at the port

water: coastal               # green haze: backscatter grows with the board distance
sensor:
  blur_sigma_px: 1.3         # soft focus through the dome (Gaussian sigma, px)

checkerboard:
  squares: [9, 7]            # 8 × 6 inner corners
  square: 0.030
  margin_squares: 0.5

calib_scene:
  plate_margin_m: 0.06       # a dark plate well beyond the print: its edge looks like another row
  plate_colour: [0.04, 0.04, 0.045]
  target_band: [0.1, 0.9]

calib:
  water:
    count: 40
    distance_m: [0.35, 1.1]
    max_tilt_deg: 45
    max_roll_deg: 40
    background_m: 1.5
  air: null
  image_format: jpg
  jpeg_quality: 92
  margin_px: 4
  min_square_px: 14
  tape:                      # grey duct tape holding the print on the plate
    count: 8
    width_m: 0.05
    length_m: 0.09
    over_m: 0.014            # onto the print's white margin (15 mm), not onto the squares
    colour: [0.30, 0.30, 0.30]
  hand:                      # a hand holding the board in this fraction of the views
    fraction: 0.35
    placements: 3
    height_m: 0.02
    reach_m: [0.04, 0.08]    # fingers onto the pattern
    colour: [0.40, 0.26, 0.20]
  outside:                   # this fraction of the views runs out of the image
    fraction: 0.25
    min_visible: 0.4         # at least this fraction of the inner corners stays inside
    band: [-0.15, 1.15]
