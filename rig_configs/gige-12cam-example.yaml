# EXAMPLE (edit before use): a hardware-triggered GigE Vision cage, 12 cameras at 120 Hz.
#
# An external sync generator drives every camera's opto-isolated input (Line0 here) at 120 Hz;
# the cameras are armed with TriggerMode=On / TriggerSource=Line0 before the first pulse, so frame
# k of every camera belongs to pulse k, and frame-id gaps are counted as device drops.
# Each camera runs in its own worker process; run them on the capture hosts with e.g.
#
#   cagecap worker --rig rig_configs/gige-12cam-example.yaml --cameras c01,c02,c03,c04,c05,c06 \
#                  --connect tcp://tracker-host:5555 --stats tcp://tracker-host:5556
#
# and start the sync generator after every worker reports state "running".
# Replace: the .cti path (your camera vendor's GenTL producer), the serial numbers, exposure,
# and the calibration (cagecap calibrate writes it).  docs/cameras.md explains every key.
name: gige-12cam-example
fps: 120
sync:
  mode: hardware
  trigger_line: Line0
network:
  blobs_endpoint: tcp://tracker-host:5555
  stats_endpoint: tcp://tracker-host:5556
volume:
  min_mm: [-3000, -3000, 0]
  max_mm: [3000, 3000, 2500]
cameras:
  # 2048 x 1536 Mono8 sensors, 400 us exposure (IR strobe ring synchronised to the exposure).
  # num_buffers 16 x 3 MB; NewestOnly would hide stalls from frame ids: keep OldestFirst.
  - {id: c01, backend: genicam, resolution: [2048, 1536], pixel_format: Mono8, exposure_us: 400, gain_db: 0,
     host: capture-a, source: {cti: /opt/vendor/lib/GenTL/vendor_gev.cti, serial: "21000001",
                               trigger_activation: RisingEdge, num_buffers: 16, chunk_data: true},
     detector: {threshold: 80, min_area_px: 3, max_markers: 200}}
  - {id: c02, backend: genicam, resolution: [2048, 1536], pixel_format: Mono8, exposure_us: 400, gain_db: 0,
     host: capture-a, source: {cti: /opt/vendor/lib/GenTL/vendor_gev.cti, serial: "21000002",
                               trigger_activation: RisingEdge, num_buffers: 16, chunk_data: true},
     detector: {threshold: 80, min_area_px: 3, max_markers: 200}}
  - {id: c03, backend: genicam, resolution: [2048, 1536], pixel_format: Mono8, exposure_us: 400, gain_db: 0,
     host: capture-a, source: {cti: /opt/vendor/lib/GenTL/vendor_gev.cti, serial: "21000003",
                               trigger_activation: RisingEdge, num_buffers: 16, chunk_data: true},
     detector: {threshold: 80, min_area_px: 3, max_markers: 200}}
  - {id: c04, backend: genicam, resolution: [2048, 1536], pixel_format: Mono8, exposure_us: 400, gain_db: 0,
     host: capture-a, source: {cti: /opt/vendor/lib/GenTL/vendor_gev.cti, serial: "21000004",
                               trigger_activation: RisingEdge, num_buffers: 16, chunk_data: true},
     detector: {threshold: 80, min_area_px: 3, max_markers: 200}}
  - {id: c05, backend: genicam, resolution: [2048, 1536], pixel_format: Mono8, exposure_us: 400, gain_db: 0,
     host: capture-a, source: {cti: /opt/vendor/lib/GenTL/vendor_gev.cti, serial: "21000005",
                               trigger_activation: RisingEdge, num_buffers: 16, chunk_data: true},
     detector: {threshold: 80, min_area_px: 3, max_markers: 200}}
  - {id: c06, backend: genicam, resolution: [2048, 1536], pixel_format: Mono8, exposure_us: 400, gain_db: 0,
     host: capture-a, source: {cti: /opt/vendor/lib/GenTL/vendor_gev.cti, serial: "21000006",
                               trigger_activation: RisingEdge, num_buffers: 16, chunk_data: true},
     detector: {threshold: 80, min_area_px: 3, max_markers: 200}}
  - {id: c07, backend: genicam, resolution: [2048, 1536], pixel_format: Mono8, exposure_us: 400, gain_db: 0,
     host: capture-b, source: {cti: /opt/vendor/lib/GenTL/vendor_gev.cti, serial: "21000007",
                               trigger_activation: RisingEdge, num_buffers: 16, chunk_data: true},
     detector: {threshold: 80, min_area_px: 3, max_markers: 200}}
  - {id: c08, backend: genicam, resolution: [2048, 1536], pixel_format: Mono8, exposure_us: 400, gain_db: 0,
     host: capture-b, source: {cti: /opt/vendor/lib/GenTL/vendor_gev.cti, serial: "21000008",
                               trigger_activation: RisingEdge, num_buffers: 16, chunk_data: true},
     detector: {threshold: 80, min_area_px: 3, max_markers: 200}}
  - {id: c09, backend: genicam, resolution: [2048, 1536], pixel_format: Mono8, exposure_us: 400, gain_db: 0,
     host: capture-b, source: {cti: /opt/vendor/lib/GenTL/vendor_gev.cti, serial: "21000009",
                               trigger_activation: RisingEdge, num_buffers: 16, chunk_data: true},
     detector: {threshold: 80, min_area_px: 3, max_markers: 200}}
  - {id: c10, backend: genicam, resolution: [2048, 1536], pixel_format: Mono8, exposure_us: 400, gain_db: 0,
     host: capture-b, source: {cti: /opt/vendor/lib/GenTL/vendor_gev.cti, serial: "21000010",
                               trigger_activation: RisingEdge, num_buffers: 16, chunk_data: true},
     detector: {threshold: 80, min_area_px: 3, max_markers: 200}}
  - {id: c11, backend: genicam, resolution: [2048, 1536], pixel_format: Mono8, exposure_us: 400, gain_db: 0,
     host: capture-b, source: {cti: /opt/vendor/lib/GenTL/vendor_gev.cti, serial: "21000011",
                               trigger_activation: RisingEdge, num_buffers: 16, chunk_data: true},
     detector: {threshold: 80, min_area_px: 3, max_markers: 200}}
  - {id: c12, backend: genicam, resolution: [2048, 1536], pixel_format: Mono8, exposure_us: 400, gain_db: 0,
     host: capture-b, source: {cti: /opt/vendor/lib/GenTL/vendor_gev.cti, serial: "21000012",
                               trigger_activation: RisingEdge, num_buffers: 16, chunk_data: true},
     detector: {threshold: 80, min_area_px: 3, max_markers: 200}}
