# The calibration board of calib/water and calib/air (vbm calibrate --board-file).
type: chessboard
squares: [11, 7]
inner_corners: [10, 6]
square: 0.0198
