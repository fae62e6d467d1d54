# Synthetic 8-camera cage: a ring of 8 cameras (1280x1024, 100 Hz) around a 4 x 4 x 2.5 m
# capture volume centred on the origin, floor at Z = 0, world in mm, Z up.
# Calibrations are exact (the synthetic backend renders with them); mild barrel distortion on
# every lens so that undistortion is always exercised.
name: synthetic-8cam
fps: 100
sync:
  mode: software
volume:
  min_mm: [-2000, -2000, 0]
  max_mm: [2000, 2000, 2500]
synthetic:
  motion: walk
  seed: 1
cameras:
  - id: cam0
    backend: synthetic
    resolution: [1280, 1024]
    source: {seed: 100, noise_dn: 2.0}
    detector: {threshold: 60, min_area_px: 2}
    calibration:
      K: [[1050.0, 0, 639.5], [0, 1050.0, 511.5], [0, 0, 1]]
      dist: [-0.06, 0.02, 0.0, 0.0, 0.0]
      rvec: [1.175796475, 1.75970378, -1.282753814]
      tvec: [0.0, 856.825705, 4687.040613]
  - id: cam1
    backend: synthetic
    resolution: [1280, 1024]
    source: {seed: 101, noise_dn: 2.0}
    detector: {threshold: 60, min_area_px: 2}
    calibration:
      K: [[1050.0, 0, 639.5], [0, 1050.0, 511.5], [0, 0, 1]]
      dist: [-0.06, 0.02, 0.0, 0.0, 0.0]
      rvec: [0.473827142, 2.382089906, -1.623497884]
      tvec: [0.0, 837.676344, 4841.569822]
  - id: cam2
    backend: synthetic
    resolution: [1280, 1024]
    source: {seed: 102, noise_dn: 2.0}
    detector: {threshold: 60, min_area_px: 2}
    calibration:
      K: [[1050.0, 0, 639.5], [0, 1050.0, 511.5], [0, 0, 1]]
      dist: [-0.06, 0.02, 0.0, 0.0, 0.0]
      rvec: [0.462018282, -2.322722754, 1.693172173]
      tvec: [-0.0, 856.825705, 4687.040613]
  - id: cam3
    backend: synthetic
    resolution: [1280, 1024]
    source: {seed: 103, noise_dn: 2.0}
    detector: {threshold: 60, min_area_px: 2}
    calibration:
      K: [[1050.0, 0, 639.5], [0, 1050.0, 511.5], [0, 0, 1]]
      dist: [-0.06, 0.02, 0.0, 0.0, 0.0]
      rvec: [1.210867473, -1.812191237, 1.235087153]
      tvec: [0.0, 837.676344, 4841.569822]
  - id: cam4
    backend: synthetic
    resolution: [1280, 1024]
    source: {seed: 104, noise_dn: 2.0}
    detector: {threshold: 60, min_area_px: 2}
    calibration:
      K: [[1050.0, 0, 639.5], [0, 1050.0, 511.5], [0, 0, 1]]
      dist: [-0.06, 0.02, 0.0, 0.0, 0.0]
      rvec: [1.632195797, -1.090598364, 0.795002675]
      tvec: [-0.0, 856.825705, 4687.040613]
  - id: cam5
    backend: synthetic
    resolution: [1280, 1024]
    source: {seed: 105, noise_dn: 2.0}
    detector: {threshold: 60, min_area_px: 2}
    calibration:
      K: [[1050.0, 0, 639.5], [0, 1050.0, 511.5], [0, 0, 1]]
      dist: [-0.06, 0.02, 0.0, 0.0, 0.0]
      rvec: [1.91646359, -0.38120831, 0.259810044]
      tvec: [-0.0, 837.676344, 4841.569822]
  - id: cam6
    backend: synthetic
    resolution: [1280, 1024]
    source: {seed: 106, noise_dn: 2.0}
    detector: {threshold: 60, min_area_px: 2}
    calibration:
      K: [[1050.0, 0, 639.5], [0, 1050.0, 511.5], [0, 0, 1]]
      dist: [-0.06, 0.02, 0.0, 0.0, 0.0]
      rvec: [1.854316236, 0.368846432, -0.268874326]
      tvec: [-0.0, 856.825705, 4687.040613]
  - id: cam7
    backend: synthetic
    resolution: [1280, 1024]
    source: {seed: 107, noise_dn: 2.0}
    detector: {threshold: 60, min_area_px: 2}
    calibration:
      K: [[1050.0, 0, 639.5], [0, 1050.0, 511.5], [0, 0, 1]]
      dist: [-0.06, 0.02, 0.0, 0.0, 0.0]
      rvec: [1.684992109, 1.125875732, -0.767333284]
      tvec: [0.0, 837.676344, 4841.569822]
