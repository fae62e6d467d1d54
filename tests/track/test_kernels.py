"""The tracker's compiled kernels (track.kernels) against their numpy twins: the same numbers to
rounding and the same decisions, kernel by kernel on generated cases and for the whole tracker on
generated takes (fresh seeds), plus the background load."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from cagecap.core.cameras import CameraSet
from cagecap.core.geometry import CameraModel
from cagecap.track import fast_path as fp
from cagecap.track import kernels, ptv
from cagecap.track.config import TrackerConfig
from cagecap.track.frame_blobs import FrameBlobs
from cagecap.track.reconstruct import refine_settled
from cagecap.track.tracking import Tracker

from .conftest import walking_take


@pytest.fixture(scope="module")
def loaded():
    if not kernels.load():
        pytest.skip("numba unavailable")


@pytest.fixture
def numpy_path(monkeypatch):
    """Call ``numpy_path(fn, *args)``: ``fn`` with the kernels switched off."""
    def run(fn, *args, **kw):
        with monkeypatch.context() as m:
            m.setattr(kernels, "ready", lambda: False)
            return fn(*args, **kw)
    return run


def _rig(seed: int, n_cams: int, skew: bool = False, k3: bool = False, tangential: bool = False) -> CameraSet:
    """``n_cams`` cameras on a circle 4 m around the origin looking at it, with random radial lenses."""
    rng = np.random.default_rng(seed)
    models = []
    for k in range(n_cams):
        a = 2 * np.pi * k / n_cams + rng.normal(0, 0.1)
        c = np.array([4000 * np.cos(a), 4000 * np.sin(a), 1500 + rng.normal(0, 300)])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        K = np.array([[1100 + rng.normal(0, 50), 3.0 if skew else 0.0, 640 + rng.normal(0, 5)],
                      [0, 1100 + rng.normal(0, 50), 512 + rng.normal(0, 5)], [0, 0, 1]])
        dist = np.array([rng.normal(-0.2, 0.05), rng.normal(0.1, 0.03), 0, 0, rng.normal(0, 0.02) if k3 else 0])
        if tangential:
            dist[2:4] = rng.normal(0, 1e-3, 2)
        models.append(CameraModel.from_Rt(K, dist, R, -R @ c, image_size=(1280, 1024)))
    return CameraSet.from_models(models, ((-1500, -1500, 0), (1500, 1500, 2000)), 100.0)


def _frame(cams: CameraSet, rng: np.random.Generator, M: int, junk: int = 5):
    """M points seen by random subsets of the cameras (0.2 px noise), plus ``junk`` stray blobs per
    camera -> raw px per camera, (C, M) blob index of each point's view (-1 none), the points."""
    X = rng.uniform((-800, -800, 200), (800, 800, 1800), (M, 3))
    raw, obs = [], np.full((cams.n, M), -1, np.int64)
    for c, m in enumerate(cams.models):
        seen = np.flatnonzero(rng.random(M) < 0.7)
        uv = m.project(X[seen]) + rng.normal(0, 0.2, (seen.size, 2))
        stray = rng.uniform((0, 0), (1280, 1024), (junk, 2))
        order = rng.permutation(seen.size + junk)
        pts = np.concatenate([uv, stray])[order]
        obs[c, seen] = np.argsort(order)[:seen.size]
        raw.append(pts)
    return raw, obs, X


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("lens", ["radial", "k3+skew", "tangential"])
def test_undistortion_is_the_numpy_one(loaded, numpy_path, seed, lens):
    cams = _rig(seed, 6, skew=lens == "k3+skew", k3=lens == "k3+skew", tangential=lens == "tangential")
    raw, _, _ = _frame(cams, np.random.default_rng(100 + seed), 30)
    raw[2] = raw[2][:0]  # a camera without blobs
    a = FrameBlobs.from_px(cams, raw)
    b = numpy_path(FrameBlobs.from_px, cams, raw)
    assert np.array_equal(a.offs, b.offs) and np.array_equal(a.cam, b.cam) and np.array_equal(a.slot, b.slot)
    assert np.isnan(a.xn_flat[-1]).all() and np.isnan(a.up_flat[-1]).all()
    np.testing.assert_allclose(a.xn_flat[:-1], b.xn_flat[:-1], rtol=0, atol=1e-14)
    np.testing.assert_allclose(a.up_flat[:-1], b.up_flat[:-1], rtol=0, atol=1e-9)  # px
    # and it is the camera model's own undistortion
    for c in range(cams.n):
        np.testing.assert_allclose(a.xn[c], cams.normalise(c, raw[c]), rtol=0, atol=1e-11)


@pytest.mark.parametrize("seed", range(6))
def test_refinement_is_the_numpy_one(loaded, numpy_path, seed):
    """Points with wrong views (swapped blobs), 2-view and 1-view points, far outliers: the same views
    kept, the same positions, residuals, settled flags and normal matrices."""
    rng = np.random.default_rng(seed)
    cams = _rig(seed, 8)
    raw, obs, X = _frame(cams, rng, 60)
    wrong = rng.random(obs.shape) < 0.08  # some views take another blob
    for c in range(cams.n):
        n_c = raw[c].shape[0]
        obs[c, wrong[c]] = rng.integers(0, n_c, int(wrong[c].sum()))
    obs[:, :3] = -1
    obs[:2, 0] = 0   # a two-view point
    obs[0, 1] = 0    # a one-view point
    fb = FrameBlobs.from_px(cams, raw)
    cfg = TrackerConfig()
    a = refine_settled(cams, cfg, fb, obs)
    b = numpy_path(refine_settled, cams, cfg, fb, obs)
    assert np.array_equal(a.obs, b.obs)
    assert np.array_equal(a.settled, b.settled)
    ok = np.isfinite(b.residual)
    assert np.array_equal(np.isfinite(a.residual), ok) and ok.sum() > 40
    assert (~a.settled).sum() + (a.obs != obs).sum() > 0  # the case has outliers to drop
    np.testing.assert_allclose(a.X[ok], b.X[ok], rtol=0, atol=1e-7)  # mm
    np.testing.assert_allclose(a.residual[ok], b.residual[ok], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(a.normal[ok], b.normal[ok], rtol=1e-9, atol=1e-9 * np.abs(b.normal[ok]).max())
    # the result is the truth where no wrong view is left
    good = ok & ~(wrong & (a.obs >= 0)).any(axis=0)
    assert np.sqrt(np.mean(np.sum((a.X[good] - X[good]) ** 2, axis=1))) < 1.0


@pytest.mark.parametrize("seed", range(6))
def test_fast_path_is_the_numpy_one(loaded, numpy_path, seed):
    """Search regions from the tracks' windows and projections, and the exclusive assignment with
    close pairs (a blob nearest to two tracks), crowded regions (more than MAX_CANDIDATES blobs) and
    empty cameras."""
    rng = np.random.default_rng(seed)
    cams = _rig(seed, 8)
    raw, _, X = _frame(cams, rng, 50, junk=3)
    T = X.shape[0]
    pred = X + rng.normal(0, 1.5, X.shape)
    pred[rng.random(T) < 0.1] = np.nan
    hist2 = np.full((T, cams.n, 3, 2), np.nan)
    for c, m in enumerate(cams.models):
        uv = cams.to_pixels(cams.normalise(c, m.project(X))[None])[0]
        hist2[:, c, 2] = uv + rng.normal(0, 0.5, (T, 2))
        hist2[:, c, 1] = uv - 1.0
        hist2[rng.random(T) < 0.5, c, 0] = uv[0] - 2.0
        hist2[rng.random(T) < 0.3, c, 1:] = np.nan
    missing = rng.integers(0, 3, T) * (rng.random(T) < 0.3)
    own = rng.random(T) < 0.7
    cfg = TrackerConfig()
    q, r = fp.fast_regions(cams, cfg, pred, own, hist2, missing)
    q0, r0 = numpy_path(fp.fast_regions, cams, cfg, pred, own, hist2, missing)
    np.testing.assert_array_equal(np.isnan(q), np.isnan(q0))
    np.testing.assert_allclose(q, q0, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(r, r0)
    raw[3] = raw[3][:0]
    # crowd some regions: blobs scattered around a few tracks' predictions
    for c in (0, 1):
        near = q[c, :6][np.isfinite(q[c, :6, 0])]
        raw[c] = np.concatenate([raw[c], np.repeat(near, 6, axis=0) + rng.normal(0, 1.5, (near.shape[0] * 6, 2))])
    fb = FrameBlobs.from_px(cams, raw)
    # close pairs: two tracks predicted at nearly one blob
    q[:, 10] = q[:, 11] + 0.3
    q[:, 12] = q[:, 13] + 2.5
    a = fp.fast_path(fb, q, r)
    b = numpy_path(fp.fast_path, fb, q, r)
    assert np.array_equal(a, b)
    assert (a >= 0).sum() > 60 and (a[:, 10:12] < 0).any()
    # the KD-tree branch of the numpy path (above its dense size) gives the same
    with pytest.MonkeyPatch.context() as m:
        m.setattr(fp, "DENSE_MAX", 0)
        assert np.array_equal(numpy_path(fp.fast_path, fb, q, r), a)
    assert ptv.MAX_CANDIDATES < 6


@pytest.mark.parametrize("seed,n_cams,markers", [(21, 8, 40), (22, 8, None), (23, 12, None)])
def test_the_tracker_gives_the_same_frames(loaded, numpy_path, seed, n_cams, markers):
    """A walking actor (occlusion, merged spots, reflections, doubtful blobs) through the whole tracker,
    with and without the kernels: the same ids, flags and cameras in every frame, positions to 1e-6 mm."""
    take = walking_take(n_frames=120, n_markers=markers, n_cams=n_cams, seed=seed)
    cfg = TrackerConfig()
    cams = CameraSet.from_models(take.cams, take.volume, cfg.volume_margin_mm)

    def run():
        tr = Tracker(cams, cfg)
        return [tr.step(FrameBlobs.from_px(cams, take.blobs[f]), take.doubtful[f] if take.doubtful else None)
                for f in range(len(take.blobs))]

    from cagecap.track import jit_kernels, jit_rows, jit_state

    def signatures():
        return {(m.__name__, n): len(f.signatures) for m in (jit_kernels, jit_state, jit_rows)
                for n, f in vars(m).items() if hasattr(f, "signatures")}

    warm = signatures()
    a = run()
    assert signatures() == warm  # every call has the argument types warmed up: no frame compiles or reads a cache
    b = numpy_path(run)
    assert sum(fr.ids.size for fr in a) > 100 * 30
    for x, y in zip(a, b):
        assert np.array_equal(x.ids, y.ids) and np.array_equal(x.flags, y.flags)
        assert np.array_equal(x.cameras, y.cameras)
        np.testing.assert_allclose(x.X, y.X, rtol=0, atol=1e-6)


def test_kernels_load_in_the_background():
    kernels.start()  # idempotent, never blocks
    assert kernels.wait(120) == kernels.load()
    assert kernels.ready() or kernels.LOADER.state == "unavailable"
    if kernels.ready():  # (a missing cache is compiled by a child process first: the GIL stays free)
        assert kernels.LOADER.cached() or not os.access(Path(kernels.__file__).parent, os.W_OK)


@pytest.mark.parametrize("seed", range(4))
def test_leftover_tests_and_priors_are_the_numpy_ones(loaded, numpy_path, seed):
    """Doubtful views, blobs near last frame's leftovers, blobs on a linked track's reprojection and
    the two-view prior: the same results with and without the kernels."""
    rng = np.random.default_rng(50 + seed)
    cams = _rig(seed, 8)
    raw, obs, X = _frame(cams, rng, 40)
    fb = FrameBlobs.from_px(cams, raw)
    doubtful = rng.random(fb.n) < 0.15
    a = fp.drop_doubtful(fb, obs, doubtful)
    assert np.array_equal(a, numpy_path(fp.drop_doubtful, fb, obs, doubtful)) and (a != obs).any()
    avail = rng.random(fb.n) < 0.6
    left = fb.up_flat[:fb.n][avail] + np.c_[fb.cam[avail] * fp.CAM_OFFSET_PX, np.zeros(avail.sum())]
    before = np.concatenate([left[::3] + rng.normal(0, 0.3, left[::3].shape), rng.uniform(0, 1280, (5, 2))])
    f1 = fp.fresh_leftovers(left, avail, before)
    assert np.array_equal(f1, numpy_path(fp.fresh_leftovers, left, avail, before))
    assert 0 < f1.sum() < avail.sum()
    on = fp.not_on_linked(cams, fb, f1, X[:25])
    assert np.array_equal(on, numpy_path(fp.not_on_linked, cams, fb, f1, X[:25])) and on.sum() < f1.sum()
    from cagecap.track.triangulate import prior_from_normal

    J = rng.normal(0, 1, (30, 3, 3))
    JTJ = J @ J.transpose(0, 2, 1)
    X0, prior = rng.normal(0, 100, (30, 3)), rng.normal(0, 100, (30, 3))
    prior[3] = np.nan
    np.testing.assert_allclose(prior_from_normal(JTJ, X0, prior, 0.3),
                               numpy_path(prior_from_normal, JTJ, X0, prior, 0.3), rtol=1e-9, atol=1e-9)


def test_the_pipeline_loads_the_kernels_after_its_first_frames_and_a_long_replay_waits(monkeypatch):
    from cagecap.core.rig import load_rig
    from cagecap.track.assembly import AssembledFrame
    from cagecap.track.service import FramePipeline

    from tests.conftest import RIG8

    calls = []
    monkeypatch.setattr(kernels, "LOAD_AFTER_FRAMES", 3)
    monkeypatch.setattr(kernels, "start", lambda: calls.append("start"))
    monkeypatch.setattr(kernels, "wait", lambda timeout_s=None: calls.append("wait") or False)
    rig = load_rig(RIG8)
    live = FramePipeline(rig, TrackerConfig())
    empty = AssembledFrame(0, [None] * len(rig.camera_ids), 0)
    for k in range(5):
        live.process(empty)
        assert calls == ([] if k < 2 else ["start"])
    calls.clear()
    short = FramePipeline(rig, TrackerConfig(), realtime=False)
    short.plan_replay(2)
    short.process(empty)
    assert calls == []  # a short replay: the numpy path throughout, no load
    long = FramePipeline(rig, TrackerConfig(), realtime=False)
    long.plan_replay(3)
    assert calls == ["start"]
    long.process(empty)
    long.process(empty)
    assert calls == ["start", "wait"]  # once, before the first frame


@pytest.mark.parametrize("seed", range(4))
def test_epipolar_pairs_are_the_numpy_ones(loaded, numpy_path, seed):
    """The new-marker search's candidate pairs: the same pairs in the same order, all blobs or only
    pairs with a fresh one; and the points reconstructed from them."""
    from cagecap.track import correspondence as co

    rng = np.random.default_rng(70 + seed)
    cams = _rig(seed, 8)
    raw, _, X = _frame(cams, rng, 40)
    fb = FrameBlobs.from_px(cams, raw)
    cfg = TrackerConfig()
    avail = rng.random(fb.n) < 0.8
    for fresh in (None, rng.random(fb.n) < 0.2):
        a = co._pair_candidates(cams, fb, avail, cfg.epipolar_px, fresh)
        b = numpy_path(co._pair_candidates, cams, fb, avail, cfg.epipolar_px, fresh)
        assert all(np.array_equal(x, y) for x, y in zip(a, b)) and a[0].size > 40
    seeds = rng.uniform((-800, -800, 200), (800, 800, 1800), (30, 3))
    seeds[:10] = X[:10] + rng.normal(0, 0.3, (10, 3))
    obs0 = np.full((cams.n, 30), -1, np.int64)
    obs0[0, :5] = 0
    j = co._join(cams, fb, avail, seeds, obs0, 1.5)
    assert np.array_equal(j, numpy_path(co._join, cams, fb, avail, seeds, obs0, 1.5)) and (j >= 0).sum() > 20
    p = co.reconstruct(cams, cfg, fb, avail)
    q = numpy_path(co.reconstruct, cams, cfg, fb, avail)
    assert np.array_equal(p.obs, q.obs) and p.X.shape[0] > 15
    np.testing.assert_allclose(p.X, q.X, rtol=0, atol=1e-7)


@pytest.mark.parametrize("seed", [181, 182, 183])
def test_frame_blobs_of_wire_packets_are_those_of_the_blob_fields(seed):
    """The pipeline's frame building from decoded packets (their buffers joined, x, y and roundness
    read through one dtype) gives the numbers of the field-by-field path, with absent cameras, empty
    packets and a whole empty frame."""
    from cagecap.core import wire
    from cagecap.core.blobs import make_blobs
    from cagecap.core.rig import load_rig
    from cagecap.track.service import FramePipeline

    from tests.conftest import RIG8

    rng = np.random.default_rng(seed)
    rig = load_rig(RIG8)
    pipe = FramePipeline(rig, TrackerConfig())
    for case in range(20):
        packets: list[wire.BlobPacket | None] = []
        for cam in rig.camera_ids:
            n = int(rng.integers(0, 12)) if case else 0
            b = make_blobs(rng.uniform(0, 1280, n), rng.uniform(0, 1024, n), area=rng.uniform(1, 30, n),
                           roundness=np.where(rng.random(n) < 0.3, 0.0, rng.uniform(0, 1, n)))
            p = wire.BlobPacket(cam, case, case, -1, 1, 1.0, 1.0, 0, b)
            packets.append(None if rng.random() < 0.2 else wire.decode([bytes(f) for f in wire.encode(p)]))
        fb, doubtful = pipe.frame_blobs(packets)
        # the same blobs as other arrays (a field subset: not the wire's dtype) take the by-field path
        other = [None if p is None else type(p)(**{**p.__dict__, "blobs": p.blobs[["x", "y", "roundness"]]})
                 for p in packets]
        fb2, doubtful2 = pipe.frame_blobs(other)
        assert np.array_equal(fb.xn_flat, fb2.xn_flat, equal_nan=True) and np.array_equal(fb.offs, fb2.offs)
        assert np.array_equal(fb.up_flat, fb2.up_flat, equal_nan=True) and np.array_equal(doubtful, doubtful2)
        assert fb.n == sum(0 if p is None else p.blobs.size for p in packets)


@pytest.mark.parametrize("seed", range(1800, 1806))
def test_selection_of_new_points_is_the_numpy_one(loaded, numpy_path, seed):
    """The new-marker search's greedy blob-exclusive selection (correspondence._select): the same points
    in the same order and the same blobs taken away from the others (in place), on generated candidate
    sets crowded on few blobs, with exact score ties (residuals on a coarse grid, equal supports), NaN
    and huge residuals, missing views and min_support 2 or 3."""
    from cagecap.track import correspondence as co

    rng = np.random.default_rng(seed)
    rounds = 0
    for _ in range(150):
        C = int(rng.integers(2, 9))
        per_cam = rng.integers(0, 7, C)
        offs = np.concatenate([[0], np.cumsum(per_cam)]).astype(np.int64)
        K = int(rng.integers(0, 40))
        obs = np.full((C, K), -1, np.int64)
        for c in range(C):
            if per_cam[c]:
                seen = rng.random(K) < rng.uniform(0.2, 1.0)
                obs[c, seen] = rng.integers(0, per_cam[c], int(seen.sum()))
        res = rng.choice([0.0, 0.25, 0.5, 1.0], K) if rng.random() < 0.5 else rng.exponential(1.0, K)
        res[rng.random(K) < 0.05] = np.nan
        res[rng.random(K) < 0.05] = 5000.0
        ms = int(rng.integers(2, 4))
        a_obs, b_obs = obs.copy(), obs.copy()
        a = co._select(a_obs, res, offs, ms)
        with np.errstate(invalid="ignore"):  # numpy's maximum on a NaN score says so
            b = numpy_path(co._select, b_obs, res, offs, ms)
        assert np.array_equal(a, b) and a.dtype == b.dtype
        assert np.array_equal(a_obs, b_obs)
        rounds += int(a.size > 1 and not np.array_equal(obs, b_obs))
    assert rounds > 30  # cases where blobs were taken from points still in the running


@pytest.mark.parametrize("seed", range(1810, 1814))
def test_two_view_seeds_are_the_numpy_ones(loaded, seed):
    """The new-marker search's seeds: each candidate pair's linear DLT (kernels.seed_points) against
    track.triangulate.dlt_linear of the same two views, to rounding, on generated frames (true pairs and
    wrong pairs, near and far points, skewed lenses)."""
    from cagecap.track import correspondence as co
    from cagecap.track.frame_blobs import gather
    from cagecap.track.triangulate import constants_of, dlt_linear

    rng = np.random.default_rng(seed)
    cams = _rig(seed, 8, skew=seed % 2 == 1)
    raw, _, _ = _frame(cams, rng, 40)
    fb = FrameBlobs.from_px(cams, raw)
    ca, ba, cb, bb = co._pair_candidates(cams, fb, np.ones(fb.n, bool), 50.0)
    E = ca.size
    assert E > 200
    obs = np.full((cams.n, E), -1, np.int64)
    obs[ca, np.arange(E)] = ba
    obs[cb, np.arange(E)] = bb
    x, mask = gather(fb, obs)
    want = dlt_linear(cams.P, x, mask, constants_of(cams))
    got = kernels.seed_points(cams, fb, ca, ba, cb, bb)
    assert np.isfinite(want).all()
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
