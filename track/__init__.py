"""cagecap.track: 2D blobs of many cameras in, labelled 3D markers (and a skeleton) out.

Importing the package loads nothing: each module is imported where it is used, so that `cagecap
--help` and the capture workers never pay for the tracker.  The public modules, in pipeline order:

- ``assembly`` -- ``FrameAssembler``: blob packets of all cameras -> one frame, in frame order;
- ``frame_blobs`` -- ``FrameBlobs`` (one frame's blobs, undistorted once), ``Points``, ``gather``;
- ``correspondence`` -- ``reconstruct``: which blobs of C cameras are one new marker;
- ``triangulate`` -- multi-view triangulation: ``dlt_linear`` and its refinement;
- ``two_view`` -- two-ray triangulation (midpoint, Hartley-Sturm);
- ``reconstruct`` -- ``triangulate_obs``, ``refine``: 3D points from their observations;
- ``ptv`` -- the four-frame sliding window of particle tracking velocimetry;
- ``tracking`` -- ``Tracker``: the per-frame tracking algorithm (blobs -> labelled markers);
- ``fast_path`` -- ``fast_path``, ``drop_doubtful``: each track's blob predicted and found in 2D;
- ``identity`` -- ``DecisionLag``, ``RigidGroups``: what keeps an identity across glitches and gaps;
- ``relink`` -- the tracker's identity decisions after glitches and gaps (3D links, votes, rigid checks, re-links);
- ``rigid`` -- ``RigidBodyDef``, ``solve_poses``: 6-DoF poses of props;
- ``rigid_track`` -- ``RigidTracker``: which points are a body's markers, its pose per frame;
- ``skeleton`` -- ``Skeleton``, ``PoseBuilder``: the articulated skeleton and its forward kinematics;
- ``fitting`` -- skeleton fitting and the actor model (its own docstring lists its names);
- ``calib`` -- camera calibration: intrinsics, extrinsics, wand calibration of a cage;
- ``config`` -- ``TrackerConfig``: the rig file's ``tracker:`` section;
- ``outputs`` -- ``MarkerRecording``, ``write_report``: markers.csv, markers.c3d, report.json;
- ``c3d`` -- ``write_c3d``: markers.c3d to the C3D specification;
- ``trc`` -- ``write_trc``, ``export_trc``: markers.trc (OpenSim);
- ``service`` -- ``TrackerService``, ``TrackerSpec``, ``run_tracker``: the tracker process over ZeroMQ;
- ``scene`` -- ``scene_models``: what the scene description says about an actor model;
- ``streams`` -- ``StreamBridge``: the live NatNet and LSL streams off the tracker's PUB;
- ``natnet``, ``lsl_stream`` -- the NatNet server and the LabStreamingLayer outlets;
- ``replay`` -- ``replay``: a recorded session through the same pipeline;
- ``cli``, ``model_cli``, ``export_cli``, ``rigid_cli`` -- `cagecap tracker`, `replay`, `model build`, `export`,
  `rigid`.

Not here: the cameras and their geometry (cagecap.core), the detector (cagecap.detect), the
server (cagecap.server).  See docs/tracking.md.
"""
