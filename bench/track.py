"""Reconstruction + tracking speed per frame on one core (bars: 8 cams x 40 markers with undistortion
<= 3x the DLT floor, 16 cams x 100 markers with undistortion <= 1.5 ms), with a batched multi-view
DLT of the same points as the floor.

Run: python bench/track.py [--frames N] [--anipose-python PATH] [--baseline DIR [--rounds N]] [--search-twins]

Each case runs twice in the same run: with the compiled kernels (track.kernels, loaded before
timing, as the live tracker has them once its background load is done) and with the numpy path
alone (the code before the kernels), each with its own floor; both must give the same frames.
Prints per-frame CPU time (thread_time: what this process spent, the fair figure on a shared
machine) and wall time, median / p99 / mean, for the tracker step alone and with the
undistortion of the raw blobs (FrameBlobs.from_px, which the live pipeline runs first), and
the ratio to the DLT floor measured in the same run (the machine's speed varies by 2x over
minutes on a shared host: the ratio is the stable figure).

The data are the product's synthetic cage, as in the tracker's accuracy tests
(cagecap.synth.evaluation): the walking actor (body occlusion, merged spots, 2 static reflections
per camera, 0.1 px blob noise, doubtful blobs marked) wearing 40 of its markers in the synthetic-8cam
rig; 100 markers in a ring of 16 cameras (the synthetic actor wears at most 59, so a second actor
wearing 41 of its markers walks the same circle half a lap away: synth.evaluation.merge_takes, each
actor occluding only itself); and all 59 in the 8-camera rig.  With ``--anipose-python`` (a venv
with aniposelib, see bench/anipose_baseline.py) aniposelib's ``CameraGroup.triangulate`` of the
8 x 40 frames' true points (known correspondences, 0.1 px noise) is timed too: the open-source
baseline.

``--baseline DIR`` (DIR holds another revision's ``cagecap`` package, e.g. ``git archive
main`` unpacked, its top-level folders linked as DIR/cagecap/core, ...): instead, each case runs with
the compiled kernels in a fresh process of this code and of that revision (this bench's measuring code,
that revision's package), ``--rounds`` times interleaved, and prints each run's CPU p50 with undistortion
next to its own floor, the step's p99 and mean, its p50 over the frames that ran the new-marker search
(track.correspondence.reconstruct: the slow frames), the medians, their ratios to the floors, and
whether the two revisions gave the same frames (ids and positions).

``--search-twins``: the new-marker search's seed and selection kernels against their numpy twins, in
one process (the other kernels loaded in both), interleaved trackers over the same frames: the CPU of
the frames that ran the search and of all frames, and whether the frames are the same.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[0] = str(HERE.parent)  # the repository: bench.floors

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from cagecap.core.cameras import CameraSet  # noqa: E402
from cagecap.synth.evaluation import TakeArrays, merge_takes, score_tracking, take_arrays  # noqa: E402
from cagecap.track import kernels  # noqa: E402
from cagecap.track.config import TrackerConfig  # noqa: E402
from cagecap.track.frame_blobs import FrameBlobs  # noqa: E402
from cagecap.track.tracking import Tracker  # noqa: E402

from bench.floors import dlt_floor as dlt  # noqa: E402


def _take(n_cams: int, n_markers: int | None, n_frames: int, seed: int = 1) -> TakeArrays:
    """The synthetic actor walking (cagecap.synth), wearing ``n_markers`` of its 59 markers (None: all), in
    the synthetic-8cam rig or a ring of ``n_cams`` cameras: the data of the tracker's accuracy tests.
    More markers than the actor wears: a second actor wearing the rest walks the same circle, the first
    seed after ``seed`` whose path keeps >= 1 m from the first actor's (``_crowd_seed``)."""
    from cagecap.core.rig import load_rig
    from cagecap.synth import SyntheticTake
    from cagecap.synth.cage import actor_with_markers, ring_rig

    rig = load_rig("synthetic-8cam") if n_cams == 8 else ring_rig(n_cams)
    st = SyntheticTake(rig, motion="walk", n_frames=n_frames, seed=seed, static_reflections=2)
    full = st.actor.n_markers
    if n_markers is not None and n_markers < full:
        st = SyntheticTake(rig, motion="walk", n_frames=n_frames, seed=seed, static_reflections=2,
                           actor=actor_with_markers(st.actor, n_markers, seed))
    arrays = take_arrays(st, noise_px=0.1)
    if n_markers is None or n_markers <= full:
        return arrays
    other = _crowd_seed(rig, n_frames, seed, arrays.X)
    second = SyntheticTake(rig, motion="walk", n_frames=n_frames, seed=other, static_reflections=0)
    second = SyntheticTake(rig, motion="walk", n_frames=n_frames, seed=other, static_reflections=0,
                           actor=actor_with_markers(second.actor, n_markers - full, other))
    return merge_takes(arrays, take_arrays(second, noise_px=0.1))


def _crowd_seed(rig: object, n_frames: int, seed: int, X: np.ndarray) -> int:
    """The first seed after ``seed`` whose walker stays >= 1 m (pelvis-level markers) from ``X`` (F, M, 3)."""
    from cagecap.synth import SyntheticTake

    centre = np.nanmean(X, axis=1)[:, :2]
    for other in range(seed + 1, seed + 200):
        walker = SyntheticTake(rig, motion="walk", n_frames=n_frames, seed=other, static_reflections=0)  # type: ignore[arg-type]
        path = np.stack([walker.markers(f) for f in walker.frames]).mean(axis=1)[:, :2]
        if np.linalg.norm(path - centre, axis=1).min() >= 1000.0:
            return other
    raise RuntimeError("no second walker keeps 1 m away")


def bench(n_cams: int, n_markers: int, n_frames: int, warm: int = 20, actor: bool = False,
          compiled: bool = True) -> dict:
    take = _take(n_cams, None if actor else n_markers, n_frames + warm, seed=0 if actor else 1)
    loaded = kernels.ready
    if not compiled:
        kernels.ready = lambda: False  # the numpy path alone
    try:
        return _bench(take, n_frames, warm)
    finally:
        kernels.ready = loaded


@contextlib.contextmanager
def _counting_searches() -> Iterator[list[int]]:
    """[n]: how many times the tracker ran the new-marker search (track.correspondence.reconstruct, in
    15-30 % of frames: the slow frames, the step's tail) while the block runs."""
    from cagecap.track import tracking as tracking_module

    searches = [0]
    search = tracking_module.reconstruct

    def counted(*a: object, **k: object) -> object:
        searches[0] += 1
        return search(*a, **k)  # type: ignore[arg-type]

    tracking_module.reconstruct = counted  # type: ignore[assignment]
    try:
        yield searches
    finally:
        tracking_module.reconstruct = search


def _bench(take: TakeArrays, n_frames: int, warm: int) -> dict:
    cfg = TrackerConfig()
    cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
    tr = Tracker(cams, cfg)
    wall, cpu, cpu_norm, out, ts, prep = [], [], [], [], [], []
    # floor: one batched multi-view DLT of a frame's true points with their visibility, timed
    # after every frame (interleaved: the machine's speed drifts, the ratio stays honest)
    x = np.stack([cams.normalise(c, cams.models[c].project(take.X[warm])) for c in range(cams.n)])
    mask = take.vis[warm]
    searched: list[bool] = []
    with _counting_searches() as searches:
        _frames(tr, cams, take, n_frames, warm, x, mask, searches, searched, wall, cpu, cpu_norm, prep, out, ts)
    score = score_tracking(take, out)
    ms = lambda v, q: 1e3 * float(np.percentile(v, q))  # noqa: E731
    both = np.array(cpu) + np.array(cpu_norm)
    hit = np.array(searched, bool)
    with_search = np.array(cpu)[hit] if hit.any() else np.array([np.nan])
    return {"cams": cams.n, "markers": take.X.shape[1], "wall_p50": ms(wall, 50), "wall_p99": ms(wall, 99),
            "cpu_p50": ms(cpu, 50), "cpu_p99": ms(cpu, 99), "cpu_mean": 1e3 * float(np.mean(cpu)),
            "undistort_p50": ms(cpu_norm, 50), "prepare_p50": ms(prep, 50), "total_p50": ms(both, 50),
            "total_mean": 1e3 * float(both.mean()), "search_share": float(hit.mean()),
            "search_p50": ms(with_search, 50), "search_mean": 1e3 * float(np.mean(with_search)),
            "dlt_floor": ms(ts, 50), "recall": score.recall, "rms_mm": score.rms_mm, "out": out}


def _frames(tr: Tracker, cams: CameraSet, take: TakeArrays, n_frames: int, warm: int, x: np.ndarray,
            mask: np.ndarray, searches: list[int], searched: list[bool], wall: list[float], cpu: list[float],
            cpu_norm: list[float], prep: list[float], out: list, ts: list[float]) -> None:
    for f in range(n_frames + warm):
        before = searches[0]
        tp, cp = time.perf_counter(), time.thread_time()
        tr.prepare()  # as the live tracker does after publishing (timed apart, counted in the step)
        t0, c0 = time.perf_counter(), time.thread_time()
        fb = FrameBlobs.from_px(cams, take.blobs[f])
        t0b, c1 = time.perf_counter(), time.thread_time()
        fr = tr.step(fb, take.doubtful[f] if take.doubtful else None)
        t1, c2 = time.perf_counter(), time.thread_time()
        if f >= warm:
            wall.append(t1 - t0b + (t0 - tp))
            cpu.append(c2 - c1 + (c0 - cp))
            cpu_norm.append(c1 - c0)
            prep.append(c0 - cp)
        m = fr.measured
        out.append((fr.ids[m], fr.X[m]))
        c3 = time.thread_time()
        dlt(cams.P, x, mask)
        if f >= warm:
            ts.append(time.thread_time() - c3)
            searched.append(searches[0] != before)


def anipose_baseline(python: str, n_frames: int = 100) -> dict:
    """aniposelib's triangulation of the 8 x 40 take's true points (bench/anipose_baseline.py in its venv)."""
    take = _take(8, 40, n_frames, seed=1)
    rng = np.random.default_rng(2)
    pts = np.full((n_frames, len(take.cams), take.X.shape[1], 2), np.nan)
    for f in range(n_frames):
        for c, m in enumerate(take.cams):
            uv = m.project(take.X[f]) + rng.normal(0, 0.1, (take.X.shape[1], 2))
            pts[f, c][take.vis[f, c]] = uv[take.vis[f, c]]
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "frames.npz")
        np.savez(path, K=np.stack([m.K for m in take.cams]), dist=np.stack([m.dist[:5] for m in take.cams]),
                 R=np.stack([m.R for m in take.cams]), t=np.stack([m.t for m in take.cams]),
                 size=np.array([m.image_size for m in take.cams]), pts=pts, X=take.X)
        run = subprocess.run([python, str(HERE / "anipose_baseline.py"), path], capture_output=True, text=True,
                             timeout=600, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    if run.returncode != 0:
        raise RuntimeError(f"aniposelib baseline failed: {run.stderr.strip().splitlines()[-1:]}")
    return dict(json.loads(run.stdout.strip().splitlines()[-1]))


_CASES = ((8, 40, "3x", False), (16, 100, "1.5ms", False), (8, 59, None, True))


def _bench_in(rev: str | None, cams: int, markers: int, frames: int, actor: bool, out_path: str) -> dict:
    """One case with the compiled kernels in a fresh process of this bench (the same measuring code for
    both) and the ``cagecap`` of the revision in folder ``rev`` (None: this code); its frames saved to
    ``out_path`` (.npz: ids and positions, frame after frame)."""
    code = ("import sys, json; sys.path.insert(0, sys.argv[1]); import numpy as np; "
            "from bench.track import bench; from cagecap.track import kernels; kernels.load(); "
            "r = bench(int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), actor=sys.argv[5] == '1'); "
            "out = r.pop('out'); np.savez(sys.argv[6], *[a for o in out for a in o]); print(json.dumps(r))")
    env = {**os.environ, "PYTHONPATH": rev} if rev else dict(os.environ)
    run = subprocess.run([sys.executable, "-c", code, str(HERE.parent), str(cams), str(markers), str(frames),
                          str(int(actor)), out_path], capture_output=True, text=True, env=env, cwd=rev, check=False)
    if run.returncode != 0:
        raise RuntimeError(f"bench of {rev} failed: {run.stderr.strip().splitlines()[-3:]}")
    return dict(json.loads(run.stdout.strip().splitlines()[-1]))


def _same_frames(a: str, b: str) -> bool:
    with np.load(a) as x, np.load(b) as y:
        return len(x.files) == len(y.files) and all(
            x[k].shape == y[k].shape and np.allclose(x[k], y[k], atol=1e-6, equal_nan=True) for k in x.files)


def against(baseline: str, frames: int, rounds: int) -> int:
    """Every case: this code and ``baseline``, each in fresh processes, ``rounds`` times interleaved."""
    here = str(HERE.parent)
    print(f"this code ({here}) against {baseline}, {rounds} interleaved rounds per case, compiled kernels")
    with tempfile.TemporaryDirectory(prefix="cagecap-bench-track-") as tmp:
        for cams, markers, _, actor in _CASES:
            runs: dict[str, list[dict]] = {"this code": [], "baseline": []}
            for r in range(rounds):
                for name in (("this code", "baseline") if r % 2 == 0 else ("baseline", "this code")):
                    rev = None if name == "this code" else baseline
                    out = os.path.join(tmp, f"{name[:4]}-{cams}-{markers}-{r}.npz")
                    res = _bench_in(rev, cams, markers, frames, actor, out)
                    runs[name].append(res)
                    print(f"  {cams:2d} x {markers:3d} round {r + 1} {name:9s}: CPU p50 with undistortion "
                          f"{res['total_p50']:.3f} ms, floor {res['dlt_floor']:.3f} ms "
                          f"({res['total_p50'] / res['dlt_floor']:.2f}x); step alone {res['cpu_p50']:.3f} ms, "
                          f"p99 {res['cpu_p99']:.3f} ms, mean {res['cpu_mean']:.3f} ms; frames with the new-marker "
                          f"search ({100 * res['search_share']:.0f} %) p50 {res['search_p50']:.3f} ms "
                          f"({res['search_p50'] / res['dlt_floor']:.2f}x), mean {res['search_mean']:.3f} ms")
            med = {k: (float(np.median([x["total_p50"] for x in v])),
                       float(np.median([x["total_p50"] / x["dlt_floor"] for x in v]))) for k, v in runs.items()}
            srch = {k: float(np.median([x["search_p50"] / x["dlt_floor"] for x in v])) for k, v in runs.items()}
            mean = {k: float(np.median([x["cpu_mean"] / x["dlt_floor"] for x in v])) for k, v in runs.items()}
            same = all(_same_frames(os.path.join(tmp, f"this-{cams}-{markers}-{r}.npz"),
                                    os.path.join(tmp, f"base-{cams}-{markers}-{r}.npz")) for r in range(rounds))
            print(f"{cams:2d} cams x {markers:3d} markers: this code {med['this code'][0]:.3f} ms "
                  f"({med['this code'][1]:.2f}x its floor), baseline {med['baseline'][0]:.3f} ms "
                  f"({med['baseline'][1]:.2f}x); ratio this / baseline {med['this code'][0] / med['baseline'][0]:.3f} "
                  f"(medians); the step's mean {mean['this code']:.2f}x its floor against {mean['baseline']:.2f}x, "
                  f"on the frames with the new-marker search p50 {srch['this code']:.2f}x against "
                  f"{srch['baseline']:.2f}x; same frames: {'yes' if same else 'NO'}")
    return 0


def search_twins(frames: int, rounds: int) -> int:
    """The new-marker search's seed and selection kernels (kernels.seed_points, select_points) against
    their numpy twins (gather + dlt_linear, correspondence._select's array code) in one process, the
    other kernels loaded in both, ``rounds`` interleaved trackers per case over the same frames: the CPU
    of the frames that ran the search, of all frames, and whether the frames are the same."""
    from cagecap.track import correspondence as co
    from cagecap.track.frame_blobs import gather
    from cagecap.track.triangulate import constants_of, dlt_linear

    if not kernels.load():
        print("compiled kernels unavailable")
        return 1
    seeds, select = kernels.seed_points, co._select

    def numpy_seeds(cams: CameraSet, fb: FrameBlobs, ca: np.ndarray, ba: np.ndarray, cb: np.ndarray,
                    bb: np.ndarray) -> np.ndarray:
        E = ca.size
        obs = np.full((cams.n, E), -1, np.int64)
        obs[ca, np.arange(E)] = ba
        obs[cb, np.arange(E)] = bb
        x, mask = gather(fb, obs)
        return dlt_linear(cams.P, x, mask, constants_of(cams))

    def numpy_select(obs: np.ndarray, res: np.ndarray, offs: np.ndarray, min_support: int) -> np.ndarray:
        ready = kernels.ready
        kernels.ready = lambda: False
        try:
            return select(obs, res, offs, min_support)
        finally:
            kernels.ready = ready

    warm = 20
    with _counting_searches() as searches:
        try:
            for n_cams, markers, _, actor in _CASES:
                take = _take(n_cams, None if actor else markers, frames + warm, seed=0 if actor else 1)
                cfg = TrackerConfig()
                cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)
                fbs = [FrameBlobs.from_px(cams, take.blobs[f]) for f in range(frames + warm)]
                stats: dict[str, list[tuple[float, ...]]] = {"kernels": [], "numpy twins": []}
                outs: dict[str, list] = {}
                for r in range(rounds):
                    for mode in (("kernels", "numpy twins") if r % 2 == 0 else ("numpy twins", "kernels")):
                        pair = (seeds, select) if mode == "kernels" else (numpy_seeds, numpy_select)
                        kernels.seed_points, co._select = pair  # type: ignore[assignment]
                        tr = Tracker(cams, cfg)
                        cpu, hit, out = [], [], []
                        for f in range(frames + warm):
                            before = searches[0]
                            tr.prepare()
                            c0 = time.thread_time()
                            fr = tr.step(fbs[f], take.doubtful[f] if take.doubtful else None)
                            c1 = time.thread_time()
                            out.append((fr.ids[fr.measured], fr.X[fr.measured]))
                            if f >= warm:
                                cpu.append(c1 - c0)
                                hit.append(searches[0] != before)
                        outs[mode] = out
                        c, h = 1e3 * np.array(cpu), np.array(hit, bool)
                        stats[mode].append((float(np.mean(c[h])), float(np.median(c[h])), float(np.mean(c)),
                                            float(np.percentile(c, 99)), float(h.mean())))
                kernels.seed_points, co._select = seeds, select  # type: ignore[assignment]
                same = all(np.array_equal(a[0], b[0]) and np.allclose(a[1], b[1], atol=1e-6)
                           for a, b in zip(outs["kernels"], outs["numpy twins"]))
                med = {k: np.median(np.array(v), axis=0) for k, v in stats.items()}
                print(f"{n_cams:2d} cams x {take.X.shape[1]:3d} markers, {rounds} rounds, the search in "
                      f"{100 * med['kernels'][4]:.0f} % of the frames; step CPU (medians of the rounds): frames "
                      f"with the search mean {med['kernels'][0]:.3f} ms against {med['numpy twins'][0]:.3f} ms "
                      f"(x{med['kernels'][0] / med['numpy twins'][0]:.2f}; per round "
                      f"{min(v[0] for v in stats['kernels']):.3f}-{max(v[0] for v in stats['kernels']):.3f} against "
                      f"{min(v[0] for v in stats['numpy twins']):.3f}-{max(v[0] for v in stats['numpy twins']):.3f}), "
                      f"p50 {med['kernels'][1]:.3f} against {med['numpy twins'][1]:.3f}; all frames mean "
                      f"{med['kernels'][2]:.3f} against {med['numpy twins'][2]:.3f} ms, p99 {med['kernels'][3]:.3f} "
                      f"against {med['numpy twins'][3]:.3f} ms; same frames: {'yes' if same else 'NO'}")
        finally:
            kernels.seed_points, co._select = seeds, select  # type: ignore[assignment]
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--anipose-python", default=os.environ.get("CAGECAP_ANIPOSE_PYTHON"),
                    help="python of a venv with aniposelib: time its triangulation as the baseline")
    ap.add_argument("--baseline", default=None, metavar="DIR",
                    help="another revision's folder (with cagecap/): both timed, interleaved")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds per case with --baseline")
    ap.add_argument("--search-twins", action="store_true",
                    help="the new-marker search's seed and selection kernels against their numpy twins, one process")
    args = ap.parse_args()
    if args.search_twins:
        print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        return search_twins(args.frames, max(args.rounds, 2))
    if args.baseline:
        print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        return against(args.baseline, args.frames, args.rounds)
    print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (figures measured under this load)")
    t0 = time.perf_counter()
    have = kernels.load()
    print(f"compiled kernels: {'loaded' if have else 'UNAVAILABLE (numpy path only)'} in "
          f"{time.perf_counter() - t0:.2f} s (the live tracker loads them in the background)")
    step_840 = float("nan")
    # bars: 8 x 40 with undistortion <= 3x the floor; 16 x 100 with undistortion <= 1.5 ms
    for cams, markers, bar, actor in _CASES:
        what = "walking actor, all markers" if actor else ("two walking actors" if markers > 59 else "walking actor")
        runs = {}
        for compiled in ((False, True) if have else (False,)):
            r = runs[compiled] = bench(cams, markers, args.frames, actor=actor, compiled=compiled)
            ratio = r["total_p50"] / r["dlt_floor"]
            verdict = ""
            if bar == "3x":
                verdict = f" (bar <= 3x the floor: {'met' if ratio <= 3.0 else 'NOT met'})"
            elif bar == "1.5ms":
                verdict = f" (bar <= 1.5 ms: {'met' if r['total_p50'] <= 1.5 else 'NOT met'})"
            print(f"{r['cams']:2d} cams x {r['markers']:3d} markers ({what}), "
                  f"{'compiled kernels' if compiled else 'numpy path (before)'}: tracker step CPU p50 "
                  f"{r['cpu_p50']:.3f} ms, p99 {r['cpu_p99']:.3f} ms, mean {r['cpu_mean']:.3f} ms; wall p50 "
                  f"{r['wall_p50']:.3f} ms, p99 {r['wall_p99']:.3f} ms")
            print(f"    of which prepare (predictions and search regions, which the live tracker computes after "
                  f"publishing, off the latency path) {r['prepare_p50']:.3f} ms")
            print(f"    with undistortion ({r['undistort_p50']:.3f} ms): CPU p50 {r['total_p50']:.3f} ms, "
                  f"mean {r['total_mean']:.3f} ms; batched DLT floor {r['dlt_floor']:.3f} ms "
                  f"(with undistortion / floor {ratio:.1f}x){verdict}; "
                  f"recall {100 * r['recall']:.2f} %, RMS {r['rms_mm']:.3f} mm")
            if cams == 8 and not actor:
                step_840 = r["total_p50"]
        if len(runs) == 2:
            a, b = runs[False], runs[True]
            same = all(np.array_equal(x[0], y[0]) and np.allclose(x[1], y[1], atol=1e-6)
                       for x, y in zip(a["out"], b["out"]))
            print(f"    compiled / numpy path: {b['total_p50'] / a['total_p50']:.2f} (CPU p50 with undistortion; "
                  f"ratios to their floors {b['total_p50'] / b['dlt_floor']:.1f}x vs "
                  f"{a['total_p50'] / a['dlt_floor']:.1f}x); same frames: {'yes' if same else 'NO'}")
    if args.anipose_python:
        a = anipose_baseline(args.anipose_python)
        print(f"aniposelib CameraGroup.triangulate, the 8 x 40 take's true points (known correspondences, "
              f"0.1 px): p50 {a['p50_ms']:.3f} ms, p99 {a['p99_ms']:.3f} ms per frame, "
              f"RMS {a.get('rms_mm', -1):.3f} mm; "
              f"cagecap's whole step with undistortion is {a['p50_ms'] / step_840:.1f}x faster")
    else:
        print("aniposelib baseline: not run (give --anipose-python, see bench/anipose_baseline.py)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
