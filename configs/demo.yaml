# `vbm demo` on sample_data/ (the `basin` scenario of seed 001: a webcam in a box housing
# filming an 18 cm deep basin). These are the facts a user states about their own dive.
calibrate:
  model: flatport            # a flat acrylic port: model the refraction, not "extra distortion"
  water: fresh               # tap water (n = 1.333)
  glass: acrylic             # port material (n = 1.49)
  glass_thickness: 3mm       # measured with calipers
track:                       # deep-merged over configs/track.yaml
  camera:
    flatport_working_distance_m: 0.15   # the camera is ~15 cm above the basin floor
map:                         # deep-merged over configs/map.yaml
  rugosity:
    cell_m: 0.05             # the basin is 28 x 68 cm: rugosity per 5 cm cell instead of per 1 m²
