# `vbm map`: dense depth per keyframe, TSDF fusion, mesh, orthomosaic, DEM and rugosity.
# Distances in metres unless named otherwise; "px" are pixels of the depth images.
depth:
  scale: 0.5                 # depth images at this fraction of the video resolution (1 = full)
  neighbours: 2              # posed frames matched against each keyframe (half before it, half after)
  neighbours_from: auto      # keyframes (bundle-adjusted poses), frames (every posed frame) or auto: a keyframe
                             # near the wanted baseline, else the posed frame nearest to it (keyframes far apart)
  keyframe_tolerance: 0.5    # auto: a keyframe is near when |baseline/depth − baseline_ratio| <= this × baseline_ratio
  baseline_ratio: 0.12       # wanted baseline / scene depth of a neighbour (parallax ~7 deg: precise, still alike)
  min_baseline_ratio: 0.04   # below this a neighbour adds no depth information and is not used
  max_frame_gap_s: 4.0       # neighbours are searched this far in time from the keyframe
  range_percentiles: [2, 98] # scene depth range from the sparse points the keyframe sees ...
  range_margin: 0.35         # ... widened by this fraction of the depth on each side
  plane_step_px: 0.75        # inverse-depth planes spaced for at most this disparity step (widest neighbour)
  max_planes: 192            # cap on plane-sweep hypotheses per keyframe
  window_px: 7               # ZNCC window side (pixels of the depth image)
  min_zncc: 0.6              # a pixel's best mean ZNCC below this has no trusted depth
  min_texture: 2.0           # grey-level std (0..255) in the window below this: no texture, no depth
  consistency_planes: 1.5    # each neighbour's own best plane must lie this close to the joint one (multi-view check)
  min_views: 2               # ... for at least this many neighbours (all when fewer), and a plane is scored where at
                             # least this many see the pixel: a neighbour that does not see it no longer vetoes it
  border_px: 4               # pixels at the image border get no depth
  max_keyframes: null        # cap on keyframes used (evenly spread); null = all
  max_spacing_ratio: 0.15    # posed frames get depth too between keyframes farther apart than this × the scene
                             # depth (a depth map covers ~half the view along the track; null = keyframes only)
fusion:
  voxel_gsd: 0.8             # TSDF voxel = this × the GSD (finer than the pixels: the fused surface averages many views)
  truncation_voxels: 4.0     # TSDF truncation distance in voxels ...
  truncation_planes: 1.0     # ... or this many plane-sweep depth steps at the keyframe's median depth if wider: real
                             # footage's depths are good to ~1 plane (~6 GSD), and views one plane apart must overlap
                             # (AQUALOC clip: 47 -> 56 % of the well-lit footprint mapped; docs/measurements.md)
  max_surface_voxels: 4000000    # voxel grows so that seabed area / voxel² stays below this (~500 B each: ≤ 2 GB)
  min_weight: 2.0            # surface kept where at least this many keyframe views were fused (trims to the observed area)
  max_depth_factor: 3.0      # depths beyond this × the keyframe's median depth are not integrated
  min_component_triangles: 200   # mesh pieces with fewer triangles are dropped (floating TSDF debris)
gsd:
  auto_factor: 1.0           # default GSD = this × the median footprint of a depth-image pixel on the seabed
  min_m: 0.0002              # never finer than this ...
  max_m: 0.05                # ... nor coarser than this
raster:
  max_pixels: 40000000       # ortho/DEM grid cap; the GSD is coarsened (and map.json says so) beyond it
  scale_bar_fraction: 0.2    # the scale bar spans about this fraction of the ortho's width
  max_hole_fraction: 0.25    # holes that the map encloses (no depth on uniform patches), up to this fraction of
                             # the mapped area, get heights from their rim and colours from the keyframes (vbm.dense.fill); 0 = off
  max_hole_rim_slope: 0.25   # ... when the rim's height spread (5-95 %) is within this x the hole's diameter (no step)
coverage:                    # map.json `coverage`: the share of the seabed the keyframes saw well lit that has a height
  enabled: true              # (vbm.dense.coverage; the vehicle's dark corners and a vignetted rim are not expected in a map)
  lit_fraction: 0.25         # a keyframe pixel is well lit where its blurred grey >= this × the image's 95th percentile
  blur_fraction: 0.02        # ... blurred over this fraction of the image width
  min_views: 2               # ... by at least this many keyframes (the fusion keeps what fusion.min_weight keyframes saw)
  max_cells: 250000          # the raster is sampled on a grid coarsened to at most this many cells (one projection each per keyframe)
rugosity:
  cell_m: 1.0                # rugosity per cell of this side (the 1 m² chain-and-tape convention)
  resolution_gsd: 4.0        # the surface is measured on the DEM averaged to this × GSD (a chain link; finer counts noise as roughness)
  min_cell_coverage: 0.5     # cells with less mapped area than this fraction get no value
alignment:
  method: sim3_view          # --markers: fit this alignment of the trajectory to the marker poses: the camera
                             # centres and the points they view (a straight survey line leaves its roll to
                             # the positions' mm of lateral noise otherwise; vbm.evaluate.alignment)
  t_max_diff: 0.02           # s, pose association tolerance (as vbm evaluate)
gcp:                         # --gcp markers_layout.yaml: the fiducials' corners place the map (ground control points)
  max_frames: 600            # posed frames searched for fiducials: the keyframes plus frames evenly spread between them
                             # (~10 ms each at 640×480)
  min_views: 3               # a corner is triangulated only from at least this many frames
  min_fiducials: 3           # fewer fiducials cannot hold the map level over its extent: refused (use --align)
  outlier_factor: 3.0        # corners whose residual exceeds this × the median are dropped and the Sim(3) refitted
  iterations: 4              # refits (a flat port's ray origins are metres off the lens: in run units after a first fit)
