"""Calibration tools with file I/O: chessboard intrinsics, marker CSVs, OpenCV/ROS imports."""
