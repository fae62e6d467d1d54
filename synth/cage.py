"""Virtual cages: rigs of calibrated synthetic cameras placed where a test or a benchmark wants them.

``rig_with_cameras(centres, targets)`` points one camera from each centre at its target (mm,
world Z up); ``ring_rig(n)`` puts ``n`` cameras on a ring around the capture volume, at three
heights and staggered angles so that no two are coplanar with the actor.  Every camera is
``backend: synthetic`` with a full calibration, so a :class:`SyntheticTake` renders it and the
tracker reconstructs from it like from the bundled synthetic-8cam rig.

Not here: the actor and its motion (actor.py, motions.py) or rendering (take.py, render.py).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from cagecap.core.geometry import CameraModel
from cagecap.core.rig import Rig, rig_from_dict


@dataclass(frozen=True)
class RingLayout:
    """Where ``ring_rig`` puts its cameras (mm): radius, the heights cycled through, the aim point."""

    radius_mm: float = 4500.0
    heights_mm: tuple[float, ...] = (2200.0, 2700.0, 3200.0)
    target_mm: tuple[float, float, float] = (0.0, 0.0, 900.0)
    stagger: bool = True  # every other camera half a step further round the ring


RING = RingLayout()
RING_K = ((1050.0, 0.0, 639.5), (0.0, 1050.0, 511.5), (0.0, 0.0, 1.0))  # 1280 x 1024 px, about 63 deg wide
RING_DIST = (-0.06, 0.02, 0.0, 0.0, 0.0)
VOLUME_MM = ((-2000.0, -2000.0, 0.0), (2000.0, 2000.0, 2500.0))


def rig_with_cameras(centres: Sequence[Sequence[float]], targets: Sequence[Sequence[float]], *,
                     K: Sequence[Sequence[float]] = RING_K, dist: Sequence[float] = (0, 0, 0, 0, 0),
                     size: tuple[int, int] = (1280, 1024), source: Mapping[str, Any] | None = None,
                     synthetic: Mapping[str, Any] | None = None, fps: float = 100.0, name: str = "test",
                     volume_mm: tuple[Sequence[float], Sequence[float]] = VOLUME_MM) -> Rig:
    """Camera ``i`` at ``centres[i]`` looking at ``targets[i]`` (mm) -> a rig of calibrated synthetic cameras
    ``c0``, ``c1``, ... (``source``: each camera's synthetic options; ``synthetic``: the rig's section)."""
    cams = []
    for i, (c, t) in enumerate(zip(centres, targets)):
        m = CameraModel.look_at(np.asarray(K, float), c, t, dist=dist, image_size=size)
        assert m.rvec is not None and m.tvec is not None  # look_at builds the pose from R, t
        cam: dict[str, Any] = {"id": f"c{i}", "backend": "synthetic", "resolution": list(size),
                               "calibration": {"K": [list(map(float, r)) for r in K], "dist": [float(d) for d in dist],
                                               "rvec": m.rvec.tolist(), "tvec": m.tvec.tolist()}}
        if source:
            cam["source"] = dict(source)
        cams.append(cam)
    raw: dict[str, Any] = {"name": name, "fps": fps, "cameras": cams,
                           "volume": {"min_mm": list(volume_mm[0]), "max_mm": list(volume_mm[1])}}
    if synthetic:
        raw["synthetic"] = dict(synthetic)
    return rig_from_dict(raw)


def ring_centres(n_cams: int, layout: RingLayout = RING) -> np.ndarray:
    """-> (n, 3) mm camera centres on the ring: angles 2 pi k / n (+ half a step for odd k when staggered),
    heights cycling through ``layout.heights_mm``."""
    k = np.arange(n_cams)
    a = 2 * np.pi * (k + (0.5 * (k % 2) if layout.stagger else 0.0)) / max(n_cams, 1)
    h = np.asarray(layout.heights_mm, float)[k % len(layout.heights_mm)]
    return np.column_stack([layout.radius_mm * np.cos(a), layout.radius_mm * np.sin(a), h])


def ring_rig(n_cams: int, layout: RingLayout = RING, *, dist: Sequence[float] = RING_DIST,
             **kwargs: Any) -> Rig:
    """``n_cams`` calibrated synthetic cameras on a ring around the volume, all aimed at ``layout.target_mm``
    (any number: 2 to dozens); other keywords as :func:`rig_with_cameras`."""
    centres = ring_centres(n_cams, layout)
    return rig_with_cameras(centres.tolist(), [layout.target_mm] * n_cams, dist=dist,
                            **{"name": f"ring-{n_cams}cam", **kwargs})


def actor_with_markers(actor: Any, n_markers: int, seed: int = 0) -> Any:
    """The same actor wearing ``n_markers`` of its markers, picked at random (seeded), in their order.

    Every per-marker array of the :class:`Actor` (``labels`` and the ``marker_*`` fields) is cut
    alike, so a :class:`SyntheticTake` of the result has exactly those markers."""
    from dataclasses import fields, replace

    m = actor.n_markers
    if not 1 <= n_markers <= m:
        raise ValueError(f"n_markers must be 1..{m} (the actor wears {m}), got {n_markers}")
    keep = np.sort(np.random.default_rng([seed, 0xA7]).choice(m, n_markers, replace=False))
    cut: dict[str, Any] = {"labels": tuple(actor.labels[i] for i in keep)}
    for f in fields(actor):
        val = getattr(actor, f.name)
        if f.name.startswith("marker_") and isinstance(val, np.ndarray) and val.shape[:1] == (m,):
            cut[f.name] = val[keep]
    return replace(actor, **cut)
