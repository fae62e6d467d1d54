"""track: 3D reconstruction, tracking, skeleton fitting, calibration and the replay outputs."""
