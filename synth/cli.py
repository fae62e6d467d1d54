"""`cagecap synth`: render a synthetic take of a rig into a recorded session folder with truth."""

from __future__ import annotations

import argparse
import time

from cagecap.core.errors import ConfigError
from cagecap.synth.bodies import MARKER_SETS, PROPS
from cagecap.synth.motions import MOTIONS, ROM_DEFAULT_S


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="render a virtual actor in a rig's cameras into a session folder (+ truth)",
                       description="Render a synthetic take: a virtual actor (skeleton + 59 markers) performing "
                       "a motion, seen by the rig's calibrated cameras. Writes SESSION/ as docs/architecture.md "
                       "fixes it (PNG frames, frames.csv, blobs.csv) plus ground truth in SESSION/truth/.")
    p.add_argument("--rig", required=True, help="rig YAML, or a bundled rig name such as synthetic-8cam")
    p.add_argument("--motion", choices=MOTIONS, help="gym (the default human's range of motion), walk, jumps, "
                   "rom (range of motion of any actor: every joint in turn) (default: the rig's synthetic.motion, "
                   "else walk)")
    p.add_argument("--frames", type=int, help="number of frames (default 500; rom: 30 s)")
    p.add_argument("--out", required=True, help="session folder to create (must be empty or absent)")
    p.add_argument("--seed", type=int, help="take seed (default: the rig's synthetic.seed, else 0)")
    p.add_argument("--exercise-s", type=float, help="gym and rom: seconds per exercise (default: the take's "
                   "length shared by the exercises, at least 2 s for gym and 1 s for rom)")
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
    p.add_argument("--actor", help="random:SEED (a human with drawn proportions), arm:SEED (robot arm), "
                   "quadruped:SEED, or an actor.yaml (e.g. SESSION/truth/actor.yaml); default: the default human")
    p.add_argument("--markers", choices=MARKER_SETS, help="marker set of a generated human: pig (default), "
                   "clusters (4 per segment), sparse (1-2 on hands, feet, neck), upper (upper body only)")
    p.add_argument("--prop", action="append", choices=PROPS, default=[],
                   help="add a rigid prop attached to nothing (box: 5 markers); repeatable")
    p.add_argument("--actor-height-mm", type=float, help="scale the default actor to this height (default 1770)")
    p.add_argument("--cameras", help="comma-separated camera ids (default: all)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty --out folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cagecap.core.rig import load_rig
    from cagecap.synth.take import SyntheticTake
    from cagecap.synth.truth import write_session

    rig = load_rig(args.rig)
    if args.frames is None:
        args.frames = int(round(ROM_DEFAULT_S * rig.fps)) if args.motion == "rom" else 500
    if args.frames < 1:
        raise ConfigError(f"--frames: expected >= 1, got {args.frames}")
    opts: dict = {}
    if args.noise_dn is not None:
        opts["noise_dn"] = args.noise_dn
    if args.static_reflections is not None:
        opts["static_reflections"] = args.static_reflections
    if args.drop_rate is not None:
        opts["drop_frames"] = args.drop_rate
    if args.colour_markers:
        opts["colour_markers"] = True
    if args.actor or args.markers or args.prop:
        from cagecap.synth.bodies import make_actor

        radius = 20.0 if args.colour_markers else 7.0
        opts["actor"] = make_actor(args.actor, args.markers, args.prop, radius, args.actor_height_mm)
    elif args.actor_height_mm is not None:
        opts["actor_height_mm"] = args.actor_height_mm
    if args.exercise_s is not None:
        opts["gym_exercise_s"] = args.exercise_s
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
