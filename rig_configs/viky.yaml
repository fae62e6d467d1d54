# The Viky GenTL simulator (shipped inside the `genicam` wheel) as a three-camera rig.
#
# Each Viky device shows a white 400x400 frame with a 20x20 coloured square that moves 1 px per
# *device* frame diagonally (bouncing off the edges); in Mono8 the square is black (0) on white (255), so the detector looks
# for one dark blob of about 400 px.  Viky has no trigger nodes, no exposure/gain and no buffer
# timestamps: frames are stamped on the host, and software sync is emulated -- each camera
# free-runs at acquisition_frame_rate (4x the rig rate) and every trigger claims the first frame
# that reaches the host after it, so frame numbers match across the three cameras.
#
#   cagecap record --rig rig_configs/viky.yaml --seconds 3 --out /tmp/viky-session
name: viky
fps: 25
sync:
  mode: software
  trigger_endpoint: tcp://127.0.0.1:5560
cameras:
  - id: red
    backend: genicam
    resolution: [400, 400]
    pixel_format: Mono8
    source: {cti: viky, device_id: VikyTL_DEV_red, acquisition_frame_rate: 100, num_buffers: 8,
             fetch_timeout_ms: 100}
    detector: {polarity: dark, threshold: 128, min_area_px: 100, max_markers: 1}
  - id: green
    backend: genicam
    resolution: [400, 400]
    pixel_format: Mono8
    source: {cti: viky, device_id: VikyTL_DEV_green, acquisition_frame_rate: 100, num_buffers: 8,
             fetch_timeout_ms: 100}
    detector: {polarity: dark, threshold: 128, min_area_px: 100, max_markers: 1}
  - id: blue
    backend: genicam
    resolution: [400, 400]
    pixel_format: Mono8
    source: {cti: viky, device_id: VikyTL_DEV_blue, acquisition_frame_rate: 100, num_buffers: 8,
             fetch_timeout_ms: 100}
    detector: {polarity: dark, threshold: 128, min_area_px: 100, max_markers: 1}
