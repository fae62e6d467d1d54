# EXAMPLE: two USB webcams through V4L2 (Linux), e.g. to try cagecap with coloured markers.
#
# Webcams have no trigger input: software sync is emulated (each camera free-runs and every
# trigger from the master takes the first frame that arrives after it), so frames of the two
# cameras are up to one camera period apart.  OpenCV gives kernel buffer timestamps but no
# sequence numbers, so dropped frames are inferred from timestamp gaps.
#
#   v4l2-ctl --list-devices                       # which /dev/videoN is which camera
#   v4l2-ctl -d /dev/video0 --list-formats-ext    # sizes and rates the camera offers
#   cagecap worker --rig rig_configs/v4l2-webcam-pair.yaml --connect tcp://127.0.0.1:5555
#   cagecap trigger --rig rig_configs/v4l2-webcam-pair.yaml
#
# exposure_us is mapped to V4L2 exposure_absolute (100 us units) with auto exposure off; gain is in
# the driver's own units.  Check what the driver accepted in the worker's status (docs/cameras.md).
name: v4l2-webcam-pair
fps: 30
sync:
  mode: software
  trigger_endpoint: tcp://127.0.0.1:5560
cameras:
  - id: left
    backend: v4l2
    resolution: [1280, 720]
    pixel_format: BGR8
    exposure_us: 8000
    source: {device: /dev/video0, fourcc: MJPG, buffer_count: 2}
    detector:
      segmentation: colour
      colour: {space: hsv, target: [255, 128, 0], hue_tolerance_deg: 12}
      min_area_px: 20
  - id: right
    backend: v4l2
    resolution: [1280, 720]
    pixel_format: BGR8
    exposure_us: 8000
    source: {device: /dev/video2, fourcc: MJPG, buffer_count: 2}
    detector:
      segmentation: colour
      colour: {space: hsv, target: [255, 128, 0], hue_tolerance_deg: 12}
      min_area_px: 20
