# Settings shared by every `vbm simulate` scenario (a scenario file may override any of them).

snow_defaults:               # marine snow when a scenario says `render: {marine_snow: true}`
  density: 400               # particles per m³ (coastal water: 10²-10³ visible aggregates per m³)
  cell: 0.25                 # m, side of the hashing grid that places particles reproducibly
  size: 0.0015               # m, particle diameter
  brightness: 2.0            # scattered light relative to the veiling light
  defocus: 0.3               # blur growth near the port (px per px of focal length per 1/m, ×1e-3)
  min_range: 0.05            # m, particles closer than this are inside the port's blind zone
  max_range: 1.5             # m, farther particles are lost in the backscatter
  sink_speed: 0.01           # m/s

calib_scene:                 # the tank where calibration images are taken
  plate_margin_m: 0.02       # dark backing plate beyond the printed board's white margin
  plate_offset_m: 0.004      # plate behind the print
  plate_colour: [0.25, 0.25, 0.27]
  wall_tile_m: 0.1           # pool tiles of the wall behind the board
  wall_size_m: 12.0          # side of that wall
  air_background: [0.3, 0.3, 0.3]   # radiance of rays that miss everything in air
  target_band: [0.05, 0.95]  # board centres are aimed at pixels within this fraction of the image
