# vbm markers — defaults for fiducial detection and per-frame camera pose.

detection:
  # Sub-pixel corner refinement of ArUco/AprilTag corners: edges | subpix | contour | apriltag | none.
  # edges (default): OpenCV's subpix, then lines fitted to the marker's edges and intersected —
  # unbiased, where cv2.cornerSubPix alone pulls a marker's corners ~0.15 px inwards (≈3 mm at 1 m).
  corner_refinement: edges
  # Edge fit of `edges`: quadratic (each whole edge's offset from its chord as a parabola — lens
  # distortion and refraction bend straight edges — corners from the tangents) or line (a line per
  # half edge). On the simulated basin dive quadratic gave 0.09 deg median rotation error, line 0.11.
  edge_model: quadratic
  # Edge positions sampled per half edge (each from the gradient centroid across the edge).
  edge_samples: 24
  # How 8-bit pixel codes map to light for the edge fit: srgb (cameras blur in linear light, then
  # gamma-encode: an encoded edge sits ~0.2-0.5 px inside the black square) or none (linear data).
  linearize: srgb
  # Width of the marker's black border in modules (cv2.aruco default 1); sets how far edge profiles reach.
  marker_border_bits: 1
  # Half window (px) of the sub-pixel corner search.
  corner_refinement_win_size: 5
  # Iterations and accuracy (px) of the sub-pixel search.
  corner_refinement_max_iterations: 50
  corner_refinement_min_accuracy: 0.01
  # Smallest marker perimeter accepted, as a fraction of the image's larger side (OpenCV default 0.03).
  min_marker_perimeter_rate: 0.03
  # ChArUco: fewest adjacent markers that must confirm an interpolated chessboard corner (OpenCV default 2).
  charuco_min_markers: 2
  # ChArUco: re-find undetected board markers from the board geometry (OpenCV refineDetectedMarkers).
  charuco_try_refine_markers: true

pose:
  # Fewest image points (marker corners + ChArUco corners) for a pose; one marker gives 4.
  min_points: 4
  # Frames whose final reprojection RMS (px) exceeds this get no pose (the RMS is still written).
  max_reproj_rms_px: 3.0
  # Lone marker / planar target: the two IPPE solutions are told apart when the worse one's
  # reprojection RMS is at least this many times the better one's.
  ambiguity_ratio: 3.0
  # ... measured against at least this RMS (px), the corner noise floor, so that two near-perfect
  # fits (0.01 vs 0.04 px) do not count as a clear winner.
  ambiguity_floor_px: 0.1
  # Otherwise the solution whose rotation is closest to the last pose (within this many frames) wins.
  history_frames: 10
  # With neither a clear ratio nor a recent pose: true = keep the lower-error solution, false = no pose.
  keep_ambiguous: true
  # Gauss-Newton / Levenberg-Marquardt refinement on pixel reprojection error through the camera model.
  refine_iterations: 30
  # Stop when the pose update is below this (rad and m).
  refine_tolerance: 1.0e-10
  # Step of the numerical Jacobian (rad / m).
  jacobian_step: 1.0e-7
