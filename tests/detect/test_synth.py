"""Detection of the synthetic cage's rendered frames (synth) against its projection truth."""

from __future__ import annotations

import numpy as np
from cagecap.detect import Detector
from cagecap.synth.take import SyntheticTake


def _isolated(uv: np.ndarray, others: np.ndarray, w: int, h: int, sep: float = 14.0) -> np.ndarray:
    d = np.hypot(uv[:, None, 0] - others[None, :, 0], uv[:, None, 1] - others[None, :, 1])
    d[d == 0] = np.inf
    inside = (uv[:, 0] > 6) & (uv[:, 0] < w - 7) & (uv[:, 1] > 6) & (uv[:, 1] < h - 7)
    return inside & (d.min(axis=1) > sep)


def test_ir_frames_of_the_synthetic_cage_with_static_reflections_automasked(rig8):
    take = SyntheticTake(rig8, motion="walk", n_frames=40, cameras=["cam0", "cam3"], static_reflections=6)
    errs, found, total = [], 0, 0
    for cam in ("cam0", "cam3"):
        cfg = rig8.camera(cam)
        det = Detector.from_camera(cfg)
        w, h = cfg.resolution
        # empty volume: the reflections alone (no markers visible) stand in for the empty-cage frames
        refl = take.static_reflections(cam)
        empty = take.renderer(cam).render_ir(0, refl[:, :2], np.maximum(refl[:, 2] / 1.6, 0.55), refl[:, 3])
        det.learn_automask([empty] * 10)
        for frame in range(0, 40, 8):
            blobs = det.detect(take.render(cam, frame))
            uv = take.projections(cam, frame)[take.visible(cam, frame)]
            iso = _isolated(uv, np.vstack([uv, refl[:, :2]]), w, h)
            iso &= np.hypot(uv[:, None, 0] - refl[None, :, 0], uv[:, None, 1] - refl[None, :, 1]).min(1) > 20
            xy = np.c_[blobs["x"], blobs["y"]]
            d = np.hypot(uv[iso, None, 0] - xy[None, :, 0], uv[iso, None, 1] - xy[None, :, 1]).min(axis=1)
            total += int(iso.sum())
            found += int((d < 1.0).sum())
            errs.append(d[d < 1.0])
            # no blob at a static reflection
            if blobs.size:
                dr = np.hypot(refl[:, None, 0] - xy[None, :, 0], refl[:, None, 1] - xy[None, :, 1]).min(axis=1)
                near_marker = np.hypot(refl[:, None, 0] - uv[None, :, 0], refl[:, None, 1] - uv[None, :, 1]).min(1)
                assert np.all((dr > 3.0) | (near_marker < 10.0)), f"{cam} frame {frame}: a reflection leaked"
    assert total > 50
    assert found == total, f"found {found} of {total} isolated markers"
    rms = float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
    assert rms < 0.05, f"centre RMS {rms:.4f} px"
