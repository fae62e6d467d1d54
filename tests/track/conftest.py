"""Generated truth for the tracker tests: the product's synthetic cage (cagecap.synth) as arrays.

``walking_take(...)`` runs :class:`cagecap.synth.SyntheticTake` (the walking actor with body
self-occlusion, merged spots, static reflections, blob noise) in the bundled synthetic-8cam rig or
in a ring of any number of cameras (:func:`cagecap.synth.cage.ring_rig`) and returns it as
:class:`cagecap.synth.evaluation.TakeArrays`; ``evaluate(...)`` is the scoring of the accuracy tests
(recall, RMS, ghosts, switches: :func:`cagecap.synth.evaluation.score_tracking`).  bench/track.py
uses the same two functions of cagecap.synth.
"""

from __future__ import annotations

from cagecap.core.rig import load_rig
from cagecap.synth import SyntheticTake
from cagecap.synth.cage import actor_with_markers, ring_rig
from cagecap.synth.evaluation import TakeArrays, score_tracking, take_arrays

from tests.conftest import RIG8

Take = TakeArrays


def walking_take(n_frames: int = 300, n_markers: int | None = None, n_cams: int = 8, noise_px: float = 0.1,
                 reflections: int = 2, seed: int = 0) -> TakeArrays:
    """The synthetic actor walking for ``n_frames`` at 100 fps, wearing ``n_markers`` of its 59 markers
    (None: all), seen by the synthetic-8cam rig (``n_cams`` 8) or by a ring of ``n_cams`` cameras, with
    ``reflections`` static reflections per camera and ``noise_px`` px of blob noise."""
    rig = load_rig(RIG8) if n_cams == 8 else ring_rig(n_cams)
    st = SyntheticTake(rig, motion="walk", n_frames=n_frames, seed=seed, static_reflections=reflections)
    if n_markers is not None:  # the same actor wearing fewer markers
        st = SyntheticTake(rig, motion="walk", n_frames=n_frames, seed=seed, static_reflections=reflections,
                           actor=actor_with_markers(st.actor, n_markers, seed))
    return take_arrays(st, noise_px)


evaluate = score_tracking  # (take, [(ids (K,), xyz (K, 3)) per frame], match_mm) -> Score
