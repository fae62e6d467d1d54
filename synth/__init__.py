"""cagecap.synth: the synthetic camera cage -- a virtual actor rendered by a rig's cameras.

Public surface::

    take = SyntheticTake(rig, motion="walk", n_frames=N, seed=0, start_frame=0, **options)
    take.markers(frame), take.joints(frame), take.projections(cam, frame), take.visible(cam, frame)
    take.blobs(cam, frame, noise_px=0.0), take.render(cam, frame)
    write_session(take, out_dir)        # a recorded session folder + SESSION/truth/
    truth = load_truth(session_dir)     # the truth arrays back (truth_of(take): the same, in memory)

See docs/synthetic.md.
"""

from cagecap.synth.actor import Actor, actor_from_dict, default_actor, load_actor
from cagecap.synth.motions import MOTIONS
from cagecap.synth.take import SyntheticTake
from cagecap.synth.truth import Truth, load_truth, truth_of, write_session, write_truth

__all__ = ["Actor", "actor_from_dict", "default_actor", "load_actor", "MOTIONS", "SyntheticTake", "Truth",
           "load_truth", "truth_of", "write_session", "write_truth"]
