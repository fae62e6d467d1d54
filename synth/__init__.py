"""cagecap.synth: the synthetic camera cage -- a virtual actor rendered by a rig's cameras.

Public surface::

    take = SyntheticTake(rig, motion="walk", n_frames=N, seed=0, start_frame=0, **options)
    take.markers(frame), take.joints(frame), take.projections(cam, frame), take.visible(cam, frame)
    take.blobs(cam, frame, noise_px=0.0), take.render(cam, frame)
    write_session(take, out_dir)        # a recorded session folder + SESSION/truth/
    truth = load_truth(session_dir)     # the truth arrays back (truth_of(take): the same, in memory)

See docs/synthetic.md.
"""

from typing import TYPE_CHECKING

from cagecap.core.lazy import lazy_exports

if TYPE_CHECKING:  # for the type checker; at run time each name is imported on first use
    from cagecap.synth.actor import Actor, actor_from_dict, default_actor, load_actor
    from cagecap.synth.motions import MOTIONS
    from cagecap.synth.take import SyntheticTake
    from cagecap.synth.truth import Truth, load_truth, truth_of, write_session, write_truth

__all__ = ["Actor", "actor_from_dict", "default_actor", "load_actor", "MOTIONS", "SyntheticTake", "Truth",
           "load_truth", "truth_of", "write_session", "write_truth"]

# Importing the package imports none of its modules (`cagecap --help` and the workers stay fast):
# each public name is loaded from its module on first access.
_LAZY = {
    "Actor": "cagecap.synth.actor",
    "actor_from_dict": "cagecap.synth.actor",
    "default_actor": "cagecap.synth.actor",
    "load_actor": "cagecap.synth.actor",
    "MOTIONS": "cagecap.synth.motions",
    "SyntheticTake": "cagecap.synth.take",
    "Truth": "cagecap.synth.truth",
    "load_truth": "cagecap.synth.truth",
    "truth_of": "cagecap.synth.truth",
    "write_session": "cagecap.synth.truth",
    "write_truth": "cagecap.synth.truth",
}


__getattr__ = lazy_exports(__name__, _LAZY, globals())
