"""`cagecap calibrate intrinsics|extrinsics|wand`: the calibration commands.

Each action prints a per-camera summary, writes its result (CAM.yaml or a rig), and a PNG report
beside it (``OUT.report.png``).  User errors are CalibrationError / ConfigError (exit 2, one line).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from cagecap.core.errors import CalibrationError
from cagecap.core.geometry import CameraModel
from cagecap.core.rig import CameraConfig, Rig, load_rig, save_rig
from cagecap.track.calib import report as rp
from cagecap.track.calib.boards import parse_board
from cagecap.track.calib.camfile import provenance, provenance_header, read_camera_file, write_camera_file
from cagecap.track.calib.intrinsics import DIST_MODELS, IntrinsicsOptions, calibrate_intrinsics, detect_views
from cagecap.track.calib.sources import expand_inputs, iter_images


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="calibrate cameras: intrinsics (board), extrinsics (board), wand (cage)")
    acts = p.add_subparsers(dest="calibrate_action", metavar="ACTION", required=True)

    i = acts.add_parser("intrinsics", help="K and distortion of one camera from board images, a video or a session")
    i.add_argument("inputs", nargs="+", metavar="IMAGES_OR_VIDEO",
                   help="image files or globs, videos, or a session camera folder SESSION/<cam>")
    i.add_argument("--board", required=True, help="chessboard:9x6:25 or charuco:5x7:40:20:DICT_6X6_250 (mm)")
    i.add_argument("--out", required=True, help="CAM.yaml to write")
    i.add_argument("--model", default="standard", choices=list(DIST_MODELS),
                   help="distortion model: radial (k1 k2), radial3, standard (k1 k2 p1 p2 k3), rational (8)")
    i.add_argument("--fix-aspect-ratio", action="store_true", help="fx = fy")
    i.add_argument("--min-views", type=int, default=5)
    i.add_argument("--reject-ratio", type=float, default=3.0,
                   help="reject views whose error exceeds this many times the median (default 3)")
    i.add_argument("--step", type=int, default=1, help="use every N-th frame of videos and sessions")
    _common(i)
    i.set_defaults(func=_intrinsics)

    e = acts.add_parser("extrinsics", help="camera poses from simultaneous board views -> a rig")
    e.add_argument("--board", required=True)
    e.add_argument("--camera", action="append", required=True, metavar="ID=GLOB",
                   help="a camera's images (repeat per camera); views match by the number in the file name")
    e.add_argument("--intrinsics", action="append", default=[], metavar="ID=CAM.yaml",
                   help="a camera's intrinsics (else calibrated from its own board views)")
    e.add_argument("--out", required=True, help="rig YAML to write")
    e.add_argument("--rig", help="base rig whose cameras get the calibration (else a new rig is made)")
    e.add_argument("--name", default="calibrated", help="name of a new rig")
    e.add_argument("--fps", type=float, default=30.0, help="fps of a new rig")
    e.add_argument("--backend", default="v4l2", help="backend of a new rig's cameras")
    e.add_argument("--raw-board-frame", action="store_true",
                   help="keep OpenCV's board frame (Z into the board) instead of Z toward the cameras")
    _common(e)
    e.set_defaults(func=_extrinsics)

    w = acts.add_parser("wand", help="calibrate a whole cage from a recorded wand dance (bundle adjustment)")
    w.add_argument("session", help="recorded session folder whose rig holds each camera's K and dist")
    w.add_argument("--wand-mm", type=float, required=True, help="wand length: first to last marker, mm")
    w.add_argument("--markers", type=int, default=3, choices=(2, 3))
    w.add_argument("--middle-mm", type=float, help="3 markers: middle marker's distance from one end "
                   "(default 0.4 x the length)")
    w.add_argument("--out", required=True, help="rig YAML to write")
    w.add_argument("--lframe", help="a session of a static L-frame on the floor: sets origin and floor")
    w.add_argument("--lframe-mm", default="0,0,0;400,0,0;800,0,0;0,600,0",
                   help="L-frame marker positions in its own frame, 'x,y,z;...' mm (3 or 4 markers)")
    w.add_argument("--floor-board", help="board spec of a board lying on the floor (with --floor-image)")
    w.add_argument("--floor-image", action="append", default=[], metavar="ID=IMAGE")
    w.add_argument("--first-camera-height-mm", type=float, default=2500.0,
                   help="without L-frame/board: height of the first camera above the floor")
    w.add_argument("--refine-intrinsics", action="store_true", help="also refine focal, principal point, k1, k2")
    w.add_argument("--exclude", action="append", default=[], metavar="ID", help="leave a camera out")
    w.add_argument("--min-frames", type=int, default=10, help="fewest wand frames a camera needs")
    w.add_argument("--max-frames", type=int, default=0, help="use at most N frames (evenly spread; 0 = all)")
    _common(w)
    w.set_defaults(func=_wand)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--report", help="PNG report path (default: OUT.report.png)")
    p.add_argument("--no-report", action="store_true", help="do not write the PNG report")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _report_out(args: argparse.Namespace) -> Path | None:
    if args.no_report:
        return None
    return Path(args.report) if args.report else rp.report_path(args.out)


def _command(args: argparse.Namespace) -> list[str]:
    return ["cagecap", *sys.argv[1:]] if sys.argv and Path(sys.argv[0]).stem in ("cagecap", "cli") else \
        ["cagecap", "calibrate", args.calibrate_action]


# ---------------------------------------------------------------------------------------------- intrinsics
def _intrinsics(args: argparse.Namespace) -> int:
    board = parse_board(args.board)
    opt = IntrinsicsOptions(model=args.model, fix_aspect_ratio=args.fix_aspect_ratio, min_views=args.min_views,
                            reject_ratio=args.reject_ratio)
    inputs = expand_inputs(args.inputs)
    views, missing, size = detect_views(board, iter_images(inputs, args.step), progress=not args.quiet)
    if not views:
        raise CalibrationError(f"the board {board.spec} was found in none of the {len(missing)} image(s) "
                               f"({_few(missing)}): check --board (inner corners for a chessboard)")
    name = Path(args.out).stem
    res = calibrate_intrinsics(views, size, opt, camera=name)  # type: ignore[arg-type]
    prov = provenance(inputs, _command(args))
    data = res.to_dict(board, args.model)
    data["views_without_board"] = missing
    data["provenance"] = prov
    write_camera_file(args.out, data, provenance_header("cagecap camera calibration (intrinsics)", prov))
    K = res.camera.K
    print(f"{args.out}: fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} px, "
          f"dist {np.array2string(res.camera.dist, precision=4)}")
    print(f"  RMS {res.rms_px:.3f} px over {len(res.used)} views; {len(res.rejected)} rejected, "
          f"{len(missing)} without the board; coverage {res.coverage.cells_fraction:.0%} of the image")
    for v in res.rejected:
        print(f"  rejected {v.name}: {v.reason}")
    for wmsg in res.warnings:
        print(f"  warning: {wmsg}")
    out = _report_out(args)
    if out is not None:
        labels = [v.name for v in res.used] + [v.name for v in res.rejected]
        vals = [v.error_px for v in res.used] + [v.error_px for v in res.rejected]
        bad = [False] * len(res.used) + [True] * len(res.rejected)
        panel = rp.CameraPanel(name, res.points_px, res.residuals_px, size,  # type: ignore[arg-type]
                               (f"RMS {res.rms_px:.3f} px, {len(res.used)} views, {res.points_px.shape[0]} corners",
                                f"fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} cx {K[0, 2]:.1f} cy {K[1, 2]:.1f}"),
                               False)
        head = [f"Intrinsic calibration: {name} ({board.spec}, model {args.model})", *res.warnings]
        rp.write_png(out, rp.compose(head, [rp.camera_tile(panel, 640)], 1, [rp.bars(labels, vals, bad, 652)]))
        print(f"  report: {out}")
    return 0


def _few(names: list[str]) -> str:
    return ", ".join(names[:3]) + (f", ... {len(names)} in all" if len(names) > 3 else "")


# ---------------------------------------------------------------------------------------------- extrinsics
def _pairs(items: list[str], what: str) -> list[tuple[str, str]]:
    out = []
    for it in items:
        if "=" not in it:
            raise CalibrationError(f"{what} {it!r}: expected ID=VALUE")
        k, v = it.split("=", 1)
        out.append((k.strip(), v.strip()))
    return out


def _extrinsics(args: argparse.Namespace) -> int:
    from cagecap.track.calib.extrinsics import CameraViews, calibrate_extrinsics, view_key

    board = parse_board(args.board)
    cam_inputs: dict[str, list[str]] = {}
    for cid, pattern in _pairs(args.camera, "--camera"):
        cam_inputs.setdefault(cid, []).append(pattern)
    intr_files = dict(_pairs(args.intrinsics, "--intrinsics"))
    unknown = [k for k in intr_files if k not in cam_inputs]
    if unknown:
        raise CalibrationError(f"--intrinsics for {', '.join(unknown)}: no such --camera")
    cams: list[CameraViews] = []
    sizes: dict[str, tuple[int, int]] = {}
    all_inputs: list[str] = []
    notes: list[str] = []
    for cid, patterns in cam_inputs.items():
        inputs = expand_inputs(patterns)
        all_inputs += inputs
        views, missing, size = detect_views(board, iter_images(inputs), what=cid, progress=not args.quiet)
        if not views:
            raise CalibrationError(f"camera {cid}: the board {board.spec} was found in none of its "
                                   f"{len(missing)} image(s) ({_few(missing)})")
        if cid in intr_files:
            intr = read_camera_file(intr_files[cid])
            if intr.image_size is not None and size is not None and tuple(intr.image_size) != tuple(size):
                raise CalibrationError(f"camera {cid}: {intr_files[cid]} is for {intr.image_size[0]}x"
                                       f"{intr.image_size[1]} images, its board images are {size[0]}x{size[1]}")
            intr = CameraModel(K=intr.K, dist=intr.dist, image_size=size)
        else:
            ires = calibrate_intrinsics(views, size, IntrinsicsOptions(), camera=f"camera {cid}")  # type: ignore
            intr = ires.camera
            notes.append(f"camera {cid}: intrinsics calibrated from its {len(ires.used)} views, "
                         f"RMS {ires.rms_px:.3f} px")
        keyed: dict[str, tuple[str, object]] = {}
        for name, v in views:
            k = view_key(name)
            if k in keyed:
                raise CalibrationError(f"camera {cid}: {name} and {keyed[k][0]} have the same view number {k}; "
                                       "name the images so that one number identifies one moment")
            keyed[k] = (name, v)
        cams.append(CameraViews(cid, intr, keyed))  # type: ignore[arg-type]
        sizes[cid] = size  # type: ignore[assignment]
    res = calibrate_extrinsics(cams, toward_cameras=not args.raw_board_frame)
    prov = provenance(all_inputs, _command(args))
    rig = _rig_with(args, {f.id: f.camera for f in res.cameras}, sizes)
    lines = [f"{f.id}: RMS {f.rms_px:.3f} px over {f.observations} corners" for f in res.cameras]
    header = provenance_header("cagecap rig (extrinsics from board views)", prov) + \
        f"\nworld: board pose of view {res.world_view}" + (" (chained)" if res.chained else "") + \
        "\n" + "\n".join(lines)
    save_rig(rig, args.out, header=header)
    load_rig(args.out)  # what we wrote must load
    print(f"{args.out}: {len(res.cameras)} cameras, world = board of view {res.world_view}, "
          f"{res.shared_views} shared board poses, RMS {res.rms_px:.3f} px")
    for f in res.cameras:
        c = f.camera.center
        print(f"  {f.id:<10} centre [{c[0]:9.1f} {c[1]:9.1f} {c[2]:9.1f}] mm  RMS {f.rms_px:.3f} px  "
              f"{f.observations} corners")
    first = res.cameras[0].camera
    for f in res.cameras[1:]:
        R_rel = f.camera.R @ first.R.T
        ang = float(np.degrees(np.arccos(np.clip((np.trace(R_rel) - 1) / 2, -1, 1))))
        print(f"  {res.cameras[0].id} -> {f.id}: baseline {np.linalg.norm(f.camera.center - first.center):.2f} mm, "
              f"rotation {ang:.3f} deg")
    for n in notes + res.warnings:
        print(f"  note: {n}")
    out = _report_out(args)
    if out is not None:
        tiles = [rp.camera_tile(rp.CameraPanel(f.id, f.points_px, f.residuals_px, sizes[f.id],
                                               (f"RMS {f.rms_px:.3f} px, {f.observations} corners",),
                                               f.rms_px > 1.0)) for f in res.cameras]
        head = [f"Extrinsic calibration ({board.spec}): world = board of view {res.world_view}",
                f"RMS {res.rms_px:.3f} px; {res.shared_views} shared board poses", *res.warnings]
        cs = [f.camera for f in res.cameras]
        plan = rp.layout_top_view(np.array([c.center for c in cs]), np.array([c.R[2] for c in cs]),
                                  [f.id for f in res.cameras], None, width=740, height=300)
        rp.write_png(out, rp.compose(head, tiles, extra=[plan]))
        print(f"  report: {out}")
    return 0


def _rig_with(args: argparse.Namespace, models: dict[str, CameraModel], sizes: dict) -> Rig:
    if args.rig:
        base = load_rig(args.rig)
        cams = []
        for c in base.cameras:
            if c.id in models:
                m = models[c.id]
                if m.image_size is not None and tuple(m.image_size) != tuple(c.resolution):
                    raise CalibrationError(f"camera {c.id}: images are {m.image_size[0]}x{m.image_size[1]}, "
                                           f"the rig runs it at {c.resolution[0]}x{c.resolution[1]}")
                c = replace(c, calibration=m)
            cams.append(c)
        missing = [k for k in models if k not in base.camera_ids]
        if missing:
            raise CalibrationError(f"--rig {args.rig}: has no camera {', '.join(missing)}")
        return base.with_cameras(cams)
    cams = [CameraConfig(id=k, backend=args.backend, resolution=tuple(sizes[k]), calibration=m)  # type: ignore
            for k, m in models.items()]
    return Rig(name=args.name, fps=args.fps, cameras=tuple(cams))


# ---------------------------------------------------------------------------------------------- wand
def _points(spec: str) -> np.ndarray:
    try:
        pts = np.array([[float(x) for x in p.split(",")] for p in spec.split(";") if p.strip()])
    except ValueError as exc:
        raise CalibrationError(f"--lframe-mm {spec!r}: expected 'x,y,z;x,y,z;...' in mm") from exc
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] not in (3, 4):
        raise CalibrationError(f"--lframe-mm {spec!r}: expected 3 or 4 points of x,y,z")
    return pts


def _wand(args: argparse.Namespace) -> int:
    from cagecap.track.calib.bundle import BundleOptions
    from cagecap.track.calib.wand import WandSpec
    from cagecap.track.calib.wand_calib import WandOptions, calibrate_wand, load_wand_observations
    from cagecap.track.calib.wand_world import place_world, wand_report

    spec = WandSpec.from_args(args.wand_mm, args.markers, args.middle_mm)
    opt = WandOptions(spec=spec, bundle=BundleOptions(refine_intrinsics=args.refine_intrinsics,
                                                      progress=not args.quiet),
                      min_frames=args.min_frames, exclude=tuple(args.exclude), progress=not args.quiet)
    data = load_wand_observations(args.session, opt)
    if args.max_frames and data.frames.size > args.max_frames:
        keep = np.linspace(0, data.frames.size - 1, args.max_frames).round().astype(int)
        data = replace(data, frames=data.frames[keep], obs=data.obs[keep], blob_counts=data.blob_counts[keep])
    if not args.quiet:
        print(f"{args.session}: {data.frames.size} frames, {len(data.camera_ids)} cameras; bundle adjustment ...",
              file=sys.stderr)
    cal = calibrate_wand(data, opt)
    cams, world, T_world = place_world(cal, args, _points(args.lframe_mm))
    models = dict(zip(data.camera_ids, cams))
    cfgs = []
    for c in data.rig.cameras:
        cfgs.append(replace(c, calibration=models[c.id]) if c.id in models else c)
    rig = data.rig.with_cameras(cfgs)
    prov = provenance([str(args.session)] + ([args.lframe] if args.lframe else []), _command(args))
    lines = [f"{r.id}: {r.observations} obs, RMS {r.rms_px:.3f} px, wand {r.wand_error_mean_mm:+.2f} "
             f"+- {r.wand_error_std_mm:.2f} mm" + (f"  FLAG: {r.flag}" if r.flag else "") for r in cal.reports]
    header = provenance_header("cagecap rig (wand calibration)", prov) + f"\nworld: {world}\n" + "\n".join(lines)
    save_rig(rig, args.out, header=header)
    load_rig(args.out, recorded=True)  # it must load; its cameras keep the session's backends
    b = cal.bundle
    rms = float(np.sqrt(np.mean(np.sum(b.residuals ** 2, axis=1))))
    print(f"{args.out}: {len(cams)} cameras, {int(np.sum(~np.isnan(b.wand_X[:, 0, 0])))} wand frames, "
          f"RMS {rms:.3f} px, wand length error {cal.wand_error_mean_mm:+.3f} +- {cal.wand_error_std_mm:.3f} mm "
          f"({b.nfev} evaluations, {b.seconds:.1f} s, {b.dropped} outlier observations dropped)")
    print(f"  world: {world}")
    print(f"  {'camera':<10} {'frames':>7} {'obs':>7} {'RMS px':>7} {'wand mm':>15}")
    for r in cal.reports:
        print(f"  {r.id:<10} {r.wand_frames:>7} {r.observations:>7} {r.rms_px:>7.3f} "
              f"{r.wand_error_mean_mm:>+7.2f} +- {r.wand_error_std_mm:<5.2f}" + (f"  FLAG: {r.flag}" if r.flag else ""))
    out = _report_out(args)
    if out is not None:
        rp.write_png(out, wand_report(cal, world, cams, T_world))
        print(f"  report: {out}")
    return 0
