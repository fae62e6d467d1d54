"""`cagecap synth`: render a synthetic take of a rig into a recorded session folder with truth."""

from __future__ import annotations

import argparse
import time

from cagecap.core.errors import ConfigError
from cagecap.synth.motions import MOTIONS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="render a virtual actor in a rig's cameras into a session folder (+ truth)",
                       description="Render a synthetic take: a virtual actor (skeleton + 59 markers) performing "
                       "a motion, seen by the rig's calibrated cameras. Writes SESSION/ as docs/architecture.md "
                       "fixes it (PNG frames, frames.csv, blobs.csv) plus ground truth in SESSION/truth/.")
    p.add_argument("--rig", required=True, help="rig YAML, or a bundled rig name such as synthetic-8cam")
    p.add_argument("--motion", choices=MOTIONS, help="gym (range of motion), walk, jumps (default: the rig's "
                   "synthetic.motion, else walk)")
    p.add_argument("--frames", type=int, default=500, help="number of frames (default 500)")
    p.add_argument("--out", required=True, help="session folder to create (must be empty or absent)")
    p.add_argument("--seed", type=int, help="take seed (default: the rig's synthetic.seed, else 0)")
    p.add_argument("--start-frame", type=int, help="first frame number (default: synthetic.start_frame or 0)")
    p.add_argument("--no-images", action="store_true", help="write no PNG frames (frames.csv, blobs, truth only)")
    p.add_argument("--no-blobs", action="store_true", help="write no blobs.csv")
    p.add_argument("--noise-dn", type=float, help="sensor noise sigma in DN for every camera (overrides the rig)")
    p.add_argument("--static-reflections", type=int, help="fixed bright reflections per camera (overrides the rig)")
    p.add_argument("--drop-rate", type=float, help="fraction of frames each camera drops, in [0, 1)")
    p.add_argument("--colour-markers", action="store_true",
                   help="orange table-tennis balls on a cluttered background (BGR frames)")
    p.add_argument("--blob-noise-px", type=float, default=0.0,
                   help="Gaussian noise (px per axis) added to the ideal blobs of blobs.csv (default 0)")
    p.add_argument("--actor", help="an actor.yaml (e.g. SESSION/truth/actor.yaml) instead of the default actor")
    p.add_argument("--actor-height-mm", type=float, help="scale the default actor to this height (default 1770)")
    p.add_argument("--cameras", help="comma-separated camera ids (default: all)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty --out folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cagecap.core.rig import load_rig
    from cagecap.synth.take import SyntheticTake
    from cagecap.synth.truth import write_session

    if args.frames < 1:
        raise ConfigError(f"--frames: expected >= 1, got {args.frames}")
    rig = load_rig(args.rig)
    opts: dict = {}
    if args.noise_dn is not None:
        opts["noise_dn"] = args.noise_dn
    if args.static_reflections is not None:
        opts["static_reflections"] = args.static_reflections
    if args.drop_rate is not None:
        opts["drop_frames"] = args.drop_rate
    if args.colour_markers:
        opts["colour_markers"] = True
    if args.actor:
        from cagecap.synth.actor import load_actor

        opts["actor"] = load_actor(args.actor)
    if args.actor_height_mm is not None:
        opts["actor_height_mm"] = args.actor_height_mm
    if args.cameras:
        opts["cameras"] = [c.strip() for c in args.cameras.split(",") if c.strip()]
    take = SyntheticTake(rig, motion=args.motion, n_frames=args.frames, seed=args.seed,
                         start_frame=args.start_frame, **opts)
    t0 = time.perf_counter()
    out = write_session(take, args.out, images=not args.no_images, blobs=not args.no_blobs,
                        blob_noise_px=args.blob_noise_px, overwrite=args.overwrite, progress=not args.quiet)
    dt = time.perf_counter() - t0
    print(f"wrote {out}: {take.motion}, {take.n_frames} frames x {len(take.cameras)} cameras, "
          f"{len(take.labels)} markers, truth in {out / 'truth'} ({dt:.1f} s)")
    return 0
