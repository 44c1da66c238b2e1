# Flat-port housing presets: each entry is a `housing:` block of a flatport camera.yaml
# (vbm/camera/flatport.py, FlatPortHousing). Units: metres; the normal is the window's unit
# normal in the camera frame (x right, y down, z forward), pointing into the water.
# distance = lens projection centre -> inner glass surface along the normal; thickness = glass.
# Refractive indices: air 1.000; acrylic (PMMA) 1.49, glass (BK7-like) 1.52;
# fresh water 1.333, sea water 1.340 (index names are accepted in place of numbers).
# The values are typical starting points for `vbm calibrate --model flatport`, which refines
# distance (and the normal's tilt) from board images; measure thickness with a calliper.

webcam_box_acrylic:         # a USB webcam in a DIY acrylic box, lens close to the front wall
  normal: [0.0, 0.0, 1.0]
  distance: 0.010           # 10 mm from the lens centre to the inside of the wall
  thickness: 0.005          # 5 mm acrylic sheet
  n_air: 1.000
  n_glass: 1.49             # acrylic
  n_water: 1.333            # fresh water (pool / tank tests)

webcam_box_acrylic_sea:     # the same box used at sea
  normal: [0.0, 0.0, 1.0]
  distance: 0.010
  thickness: 0.005
  n_air: 1.000
  n_glass: 1.49
  n_water: 1.340            # sea water, ~35 PSU, ~15 °C

gopro_flat:                 # action camera in its flat-port dive housing (wide lens: use lens_model fisheye)
  normal: [0.0, 0.0, 1.0]
  distance: 0.006           # the window sits a few mm in front of the lens
  thickness: 0.003          # 3 mm glass
  n_air: 1.000
  n_glass: 1.52             # glass
  n_water: 1.340

tube_housing_acrylic:       # camera in a cylindrical tube with a flat acrylic end cap (ROV / AUV style)
  normal: [0.0, 0.0, 1.0]
  distance: 0.030           # lens recessed 30 mm behind the end cap
  thickness: 0.010          # 10 mm end cap for depth rating
  n_air: 1.000
  n_glass: 1.49
  n_water: 1.340

deep_glass_port:            # thick glass port of a deep-rated housing, camera set back
  normal: [0.0, 0.0, 1.0]
  distance: 0.060
  thickness: 0.020
  n_air: 1.000
  n_glass: 1.52
  n_water: 1.340

tilted_box_acrylic:         # a box whose front wall is not square to the lens (3° about the y axis)
  normal: [0.05234, 0.0, 0.99863]
  distance: 0.015
  thickness: 0.005
  n_air: 1.000
  n_glass: 1.49
  n_water: 1.333
