"""A small, fast variant of the bundled synthetic cage for fault-injection tests and benches.

``small_synthetic_rig(n_cameras, scale, fps)`` keeps the first cameras of ``synthetic-8cam`` and
scales their sensors (and intrinsics: focal lengths and principal point, pixel-centre convention)
by ``scale``, so that rendering, detection and PNG encoding cost a fraction of the full 1280x1024.
"""

from __future__ import annotations

from pathlib import Path

from cagecap.core.rig import Rig, load_rig, rig_from_dict, save_rig


def small_synthetic_rig(n_cameras: int = 2, scale: float = 0.25, fps: float = 50.0,
                        sync: str = "software") -> Rig:
    """The first ``n_cameras`` of synthetic-8cam at ``scale`` x resolution and ``fps`` Hz."""
    raw = load_rig("synthetic-8cam").to_dict()
    cams = raw["cameras"][:n_cameras]
    for c in cams:
        w, h = c["resolution"]
        c["resolution"] = [max(16, round(w * scale)), max(16, round(h * scale))]
        k = c["calibration"]["K"]
        # pixel centres at integers: x' = (x + 0.5) * s - 0.5
        c["calibration"]["K"] = [[k[0][0] * scale, 0.0, (k[0][2] + 0.5) * scale - 0.5],
                                 [0.0, k[1][1] * scale, (k[1][2] + 0.5) * scale - 0.5], [0.0, 0.0, 1.0]]
        c.pop("fps", None)
    raw.update(name=f"synthetic-{n_cameras}cam-small", fps=float(fps), cameras=cams)
    raw["sync"] = {**raw.get("sync", {}), "mode": sync}
    return rig_from_dict(raw)


def write_small_synthetic_rig(path: str | Path, **kw: object) -> Path:
    """:func:`small_synthetic_rig` saved as YAML at ``path``."""
    path = Path(path)
    save_rig(small_synthetic_rig(**kw), path, header="small synthetic rig (cagecap.synth.small_rig)")  # type: ignore[arg-type]
    return path
