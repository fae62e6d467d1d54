"""track.fitting: skeleton fitting and the actor model (docs/algorithms.md §7-8).

Public surface::

    build_model(X, labels) -> BuildResult          # gym take -> ActorModel (build.py)
    load_model(path) / ActorModel.save(path)         # actor.yaml (model.py)
    ModelAidedTracker(model).process(frame)          # per-frame model-aided tracking (aided.py)
    write_bvh(path, skeleton, poses, fps)            # BVH export (bvh.py)

Building blocks: segment_markers (segmentation.py), associate (association.py), local_joints
(local.py), solve_points / fit_distances / fit_all_frames (globalfit.py), Kinematics (kinematics.py).
"""

from cagecap.track.fitting.build import BuildConfig, BuildResult, build_model
from cagecap.track.fitting.model import ActorModel, load_model, model_from_dict

__all__ = ["ActorModel", "BuildConfig", "BuildResult", "build_model", "load_model", "model_from_dict"]
