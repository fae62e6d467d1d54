"""The per-frame fit on generated actors, end to end (tests and bench/model_fit.py): a learned model
from a range-of-motion take, a session with blobs removed for a share of marker-frames in < 2 views,
and the scores against the generated truth (misses, label purity, rotation centres, rigid bodies).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from cagecap.synth import SyntheticTake
from cagecap.track.model_cli import load_trajectories


def occlude(session: Path, drop: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for p in sorted(session.glob("*/blobs.csv")):
        lines = p.read_text().splitlines()
        p.write_text("\n".join([lines[0]] + [ln for ln in lines[1:] if rng.random() >= drop]) + "\n")


def under_two_views(truth, drop: float, seed: int) -> float:
    """Fraction of the marker-frames seen by >= 1 camera left in < 2 views by removing ``drop``."""
    vis = truth.visible & (np.random.default_rng(seed).random(truth.visible.shape) >= drop)  # (C, F, M)
    seen = truth.visible.sum(axis=0) >= 1
    return float(np.mean(vis.sum(axis=0)[seen] < 2))


def drop_for(truth_visible: np.ndarray, target: float, seed: int) -> float:
    """The share of blobs to remove so that ``target`` of the seen marker-frames are left in < 2
    views (bisection on :func:`under_two_views`'s estimate)."""
    class _T:
        visible = truth_visible
    lo, hi = 0.0, 0.8
    for _ in range(14):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if under_two_views(_T, mid, seed) < target else (lo, mid)
    return (lo + hi) / 2


def misses(result: Path, truth, tol_mm: float = 30.0) -> tuple[int, int, int, int]:
    """-> (missed marker-frames seen by >= 1 camera, those seen, labelled rows, rows on their marker)."""
    frames, labels, X = load_trajectories(result)
    fi = np.searchsorted(truth.frames, frames)
    T = truth.markers[fi]
    D = np.linalg.norm(X[:, :, None] - T[:, None], axis=3)
    D = np.where(np.isfinite(D), D, np.inf)
    found = np.zeros(truth.markers.shape[:2], bool)
    near = np.argmin(D, axis=2)
    ok = np.take_along_axis(D, near[..., None], axis=2)[..., 0] <= tol_mm
    for f in range(len(frames)):
        found[fi[f], near[f, ok[f]]] = True
    seen = truth.visible.sum(axis=0) >= 1
    rows = good = 0
    for k, lab in enumerate(labels):
        if lab in truth.labels:
            have = np.all(np.isfinite(X[:, k]), axis=1)
            rows += int(have.sum())
            good += int(np.sum(have & ok[:, k] & (near[:, k] == truth.labels.index(lab))))
    return int((seen & ~found).sum()), int(seen.sum()), rows, good


def learned_model(rig, actor, seed: int, folder: Path, template: str | None) -> Path:
    """`cagecap model build` (the learned topology, ``--template`` for humans) on a range-of-motion
    take of the same actor: its truth markers with 0.5 mm noise (as a replay's markers.csv) ->
    the model file.  A build the template refuses (a marker set whose learned tree is not the
    template's: upper body, sparse) is built again without it (generated joint names)."""
    from cagecap.server.cli import main as cli

    n = 100 * (len(actor.skeleton.joints) + 1)  # about 1 s per exercised joint
    take = SyntheticTake(rig, motion="rom", n_frames=n, seed=seed + 7919, actor=actor)
    X = take.range_arrays("markers", 0, n)
    X = X + np.random.default_rng(seed).normal(0.0, 0.5, X.shape)
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["frame,label,x,y,z,residual,cameras"]
    for f in range(n):
        lines.extend(f"{f},{lab},{p[0]:.3f},{p[1]:.3f},{p[2]:.3f},0.5000,4" for lab, p in zip(take.labels, X[f]))
    (folder / "markers.csv").write_text("\n".join(lines) + "\n")
    out = folder / "actor.yaml"
    args = ["model", "build", str(folder), "--out", str(out), "--max-frames", "400"]
    if template and cli(args + ["--template", template]) == 0:
        return out
    if template:
        print(f"    (built again without --template {template})")
    if cli(args) != 0:
        raise SystemExit(f"model build refused the range-of-motion take of {actor.skeleton.name}")
    return out


def centres(result: Path, truth, model) -> dict:
    """The rotation centres of a learned model against the truth's: the learned joints between two
    segments that carry markers (its root origin and template end sites are conventions, not
    centres), and the true joints between two segments that carry markers.  -> ``named``: RMS by
    joint name (None when the model's names are generated, or a name is not the truth's);
    ``matched``: RMS with the learned centres matched to the true ones one-to-one by their mean
    distance (a learned centre may stay unmatched at 30 mm: an extra joint); ``missing``: true
    centres with no learned centre within 10 mm (mean); ``extra``: learned centres matched to none,
    with their nearest true centre and its mean distance."""
    from scipy.optimize import linear_sum_assignment

    sk = model.skeleton
    centre = [n for j, n in enumerate(sk.joint_names) if sk.parents[j] >= 0 and np.any(model.marker_joint == j)]
    tsk, tmj = truth.actor.skeleton, truth.actor.marker_joint
    has = np.bincount(tmj, minlength=tsk.n_joints) > 0
    tc = [j for j in range(tsk.n_joints) if tsk.parents[j] >= 0 and has[j] and has[tsk.parents[j]]]
    rows = np.genfromtxt(result / "joints.csv", delimiter=",", names=True, dtype=None, encoding=None)
    rows = rows[rows["fitted"] == 1]
    frames = np.unique(rows["frame"].astype(int))
    fi = np.searchsorted(truth.frames, frames)
    P = np.full((len(centre), frames.size, 3), np.nan)
    for c, name in enumerate(centre):
        sel = rows[rows["joint"].astype(str) == name]
        P[c, np.searchsorted(frames, sel["frame"].astype(int))] = np.stack([sel["x"], sel["y"], sel["z"]], axis=1)
    T = truth.joints[fi].transpose(1, 0, 2)                                               # (J, F, 3)
    D = np.linalg.norm(P[:, None] - T[None], axis=3)                                      # (c, J, F)
    out: dict = {"named": None}
    if all(n in truth.joint_names for n in centre):
        err = D[np.arange(len(centre)), [truth.joint_names.index(n) for n in centre]]
        out["named"] = float(np.sqrt(np.nanmean(err ** 2)))
    mean = np.nanmean(D[:, tc], axis=2)                                                   # (c, t)
    cost = np.hstack([mean, np.full((len(centre), len(centre)), 30.0)])    # a column per "extra"
    r, c = linear_sum_assignment(cost)
    pairs = [(i, k) for i, k in zip(r, c) if k < len(tc)]
    err = np.concatenate([D[i, tc[k]] for i, k in pairs]) if pairs else np.zeros(0)
    out["matched"] = float(np.sqrt(np.nanmean(err ** 2))) if err.size else float("nan")
    got = {tc[k] for i, k in pairs if mean[i, k] <= 10.0}
    out["missing"] = [tsk.joint_names[j] for j in tc if j not in got]
    out["extra"] = [f"{centre[i]} ({tsk.joint_names[tc[int(np.argmin(mean[i]))]]} {mean[i].min():.0f} mm)"
                    for i in set(range(len(centre))) - {i for i, _ in pairs}]
    return out


def prop_errors(result: Path, truth, model) -> dict[str, dict]:
    """Per rigid body of the model: position / angle error of rigid_bodies.csv against the truth
    props.csv (the body's reference frame aligned once to the prop's by its markers: Kabsch of the
    model's reference_mm on the prop's true offsets) -> {name: {prop, frames, posed, pos_rms_mm,
    pos_p99_mm, ang_rms_deg, ang_p99_deg}} (``prop`` None: no truth prop carries its markers)."""
    from cagecap.track.rigid import quaternion_matrix

    out: dict[str, dict] = {}
    path = result / "rigid_bodies.csv"
    rows_all = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding=None) if path.exists() else None
    for body in model.rigid_bodies:
        k = next((i for i, p in enumerate(truth.actor.props) if set(body.labels) <= set(p.labels)), None)
        got: dict = {"prop": None if k is None else truth.actor.props[k].name, "frames": int(truth.frames.size),
                     "posed": 0}
        out[body.name] = got
        rows = rows_all[rows_all["name"].astype(str) == body.name] if rows_all is not None and k is not None else []
        if k is None or len(rows) == 0:
            continue
        prop = truth.actor.props[k]
        off = prop.offset[[prop.labels.index(lab) for lab in body.labels]]          # (n, 3) prop frame
        ref = np.asarray(body.reference_mm, float)                                   # (n, 3) body frame
        a, b = off - off.mean(0), ref - ref.mean(0)
        U, _, Vt = np.linalg.svd(b.T @ a)
        R0 = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt                # prop -> body frame
        t0 = ref.mean(0) - R0 @ off.mean(0)
        fi = np.searchsorted(truth.frames, rows["frame"].astype(int))
        Re = quaternion_matrix(np.stack([rows["qw"], rows["qx"], rows["qy"], rows["qz"]], axis=1))
        te = np.stack([rows["x"], rows["y"], rows["z"]], axis=1)
        Rt, tt = Re @ R0, (Re @ t0[:, None])[..., 0] + te                             # prop frame -> world
        pos = np.linalg.norm(tt - truth.prop_t[fi, k], axis=1)
        cos = (np.einsum("fij,fij->f", Rt, truth.prop_R[fi, k]) - 1) / 2
        ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        got.update(posed=int(fi.size), pos_rms_mm=float(np.sqrt(np.mean(pos ** 2))),
                   pos_p99_mm=float(np.percentile(pos, 99)), ang_rms_deg=float(np.sqrt(np.mean(ang ** 2))),
                   ang_p99_deg=float(np.percentile(ang, 99)))
    return out
