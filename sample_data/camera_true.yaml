# vbm camera file (flatport): pixels for fx fy cx cy (pixel (0,0) = centre of the
# top-left pixel, as OpenCV), metres for housing distances. Written by vbm 0.1.0.
model: flatport
lens_model: opencv
width: 640
height: 480
fx: 417.0321193091858
fy: 417.0321193091858
cx: 319.5
cy: 239.5
k1: -0.1
k2: 0.02
p1: 0.0
p2: 0.0
k3: 0.0
housing:
  normal: [0.0, 0.0, 1.0]
  distance: 0.008
  thickness: 0.003
  n_air: 1.0
  n_glass: 1.49
  n_water: 1.333
calibration:
  source: vbm simulate (ground truth)
