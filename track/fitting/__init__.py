"""track.fitting: skeleton fitting and the actor model (docs/algorithms.md §7-8).

Public surface::

    build_model(X, labels) -> BuildResult          # range-of-motion take -> ActorModel (build.py)
    load_model(path) / ActorModel.save(path)         # actor.yaml (model.py)
    ModelAidedTracker(model).process(frame)          # per-frame model-aided tracking (aided.py)
    write_bvh(path, skeleton, poses, fps)            # BVH export (bvh.py)

Building blocks: clean_trajectories (stitching.py), segment_markers (segmentation.py), learn_topology
(topology.py), match_template (naming.py), fit_sphere (local.py), solve_points (globalfit.py),
Kinematics (kinematics.py).
"""

from cagecap.track.fitting.build import BuildConfig, BuildResult, build_model
from cagecap.track.fitting.model import ActorModel, load_model, model_from_dict

__all__ = ["ActorModel", "BuildConfig", "BuildResult", "build_model", "load_model", "model_from_dict"]
