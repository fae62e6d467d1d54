"""Import and export calibrations other tools write: OpenCV FileStorage (.yml/.yaml/.xml) and
Anipose ``calibration.toml``, so users bring calibrations they already have.

OpenCV files (as written by OpenCV's calibration samples): ``camera_matrix`` (or ``K``/
``cameraMatrix``), ``distortion_coefficients`` (or ``D``/``dist``/``distCoeffs``),
``image_width``/``image_height``, optionally ``rvec``/``tvec`` (or ``R``/``T``).
Anipose: one ``[cam_N]`` table per camera with ``name``, ``size``, ``matrix``, ``distortions``,
``rotation`` (Rodrigues) and ``translation``; units are whatever the board was measured in
(cagecap takes millimetres).
"""

from __future__ import annotations

import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from cagecap.core.errors import ConfigError
from cagecap.core.geometry import CameraModel, rodrigues_inv
from cagecap.core.rig import Rig

_K_NAMES = ("camera_matrix", "cameraMatrix", "K", "M1", "intrinsic_matrix")
_D_NAMES = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "D", "dist", "D1")


def read_opencv(path: Path) -> tuple[CameraModel, tuple[int, int] | None]:
    """An OpenCV FileStorage calibration -> (camera model, image size or None)."""
    import cv2

    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise ConfigError(f"{path}: OpenCV cannot read this file as FileStorage (YAML must start with %YAML:1.0)")
    try:
        def mat(names: tuple[str, ...]) -> np.ndarray | None:
            for n in names:
                node = fs.getNode(n)
                if not node.empty():
                    m = node.mat()
                    if m is not None:
                        return np.asarray(m, dtype=np.float64)
            return None

        K = mat(_K_NAMES)
        if K is None or K.shape != (3, 3):
            raise ConfigError(f"{path}: no 3x3 camera matrix (looked for {', '.join(_K_NAMES)})")
        D = mat(_D_NAMES)
        dist = np.zeros(5) if D is None else D.reshape(-1)
        rvec = mat(("rvec", "rotation"))
        R = mat(("R",))
        tvec = mat(("tvec", "T", "translation"))
        if rvec is None and R is not None and R.shape == (3, 3):
            rvec = rodrigues_inv(R)
        size = None
        w, h = fs.getNode("image_width"), fs.getNode("image_height")
        if not w.empty() and not h.empty():
            size = (int(w.real()), int(h.real()))
        else:
            s = mat(("image_size", "imageSize"))
            if s is not None and s.size == 2:
                size = (int(s.reshape(-1)[0]), int(s.reshape(-1)[1]))
    finally:
        fs.release()
    cam = CameraModel(K=K, dist=dist, rvec=None if rvec is None or tvec is None else rvec.reshape(3),
                      tvec=None if rvec is None or tvec is None else tvec.reshape(3), image_size=size)
    return cam, size


def write_opencv(path: Path, cam: CameraModel) -> None:
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        if cam.image_size is not None:
            fs.write("image_width", int(cam.image_size[0]))
            fs.write("image_height", int(cam.image_size[1]))
        fs.write("camera_matrix", cam.K)
        fs.write("distortion_coefficients", cam.dist.reshape(1, -1))
        if cam.has_extrinsics:
            fs.write("rvec", cam.rvec.reshape(3, 1))  # type: ignore[union-attr]
            fs.write("tvec", cam.tvec.reshape(3, 1))  # type: ignore[union-attr]
    finally:
        fs.release()


def read_anipose(path: Path) -> dict[str, CameraModel]:
    """Anipose calibration.toml -> {camera name: model}, in file order."""
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read as TOML: {exc}") from exc
    out: dict[str, CameraModel] = {}
    for key, tab in data.items():
        if key == "metadata" or not isinstance(tab, dict):
            continue
        try:
            name = str(tab.get("name", key))
            size = tuple(int(x) for x in tab["size"])
            out[name] = CameraModel(K=np.asarray(tab["matrix"], dtype=np.float64),
                                    dist=np.asarray(tab["distortions"], dtype=np.float64),
                                    rvec=np.asarray(tab["rotation"], dtype=np.float64),
                                    tvec=np.asarray(tab["translation"], dtype=np.float64),
                                    image_size=(size[0], size[1]))
        except (KeyError, ValueError, TypeError) as exc:
            raise ConfigError(f"{path}: [{key}]: expected name, size, matrix, distortions, rotation, "
                              f"translation ({exc})") from exc
    if not out:
        raise ConfigError(f"{path}: no [cam_N] tables found")
    return out


def write_anipose(path: Path, cams: dict[str, CameraModel], error: float | None = None) -> None:
    import tomli_w

    data: dict[str, Any] = {}
    for i, (name, cam) in enumerate(cams.items()):
        cam._need_extrinsics()
        data[f"cam_{i}"] = {"name": name, "size": list(cam.image_size or (0, 0)), "matrix": cam.K.tolist(),
                            "distortions": cam.dist.tolist(), "rotation": cam.rvec.tolist(),  # type: ignore[union-attr]
                            "translation": cam.tvec.tolist()}  # type: ignore[union-attr]
    data["metadata"] = {"adjusted": False, "error": float(error) if error is not None else 0.0}
    path.write_text(tomli_w.dumps(data))


def import_calibration(rig: Rig, path: Path, camera: str | None = None) -> Rig:
    """Return ``rig`` with the calibration(s) in ``path`` applied to its cameras (by name)."""
    if path.suffix == ".toml":
        models = read_anipose(path)
        unknown = [n for n in models if n not in rig.camera_ids]
        if unknown:
            raise ConfigError(f"{path}: cameras {', '.join(unknown)} are not in rig {rig.name!r} "
                              f"(rig cameras: {', '.join(rig.camera_ids)})")
    else:
        if camera is None:
            raise ConfigError(f"{path}: an OpenCV file holds one camera: say which with --camera")
        cam, _ = read_opencv(path)
        models = {camera: cam}
        rig.camera(camera)
    cams = []
    for c in rig.cameras:
        m = models.get(c.id)
        if m is not None:
            if m.image_size is not None and tuple(m.image_size) != tuple(c.resolution):
                raise ConfigError(f"{path}: camera {c.id}: calibration is for {m.image_size[0]}x{m.image_size[1]}, "
                                  f"the rig runs it at {c.resolution[0]}x{c.resolution[1]}")
            m = replace(m, image_size=c.resolution)
            c = replace(c, calibration=m)
        cams.append(c)
    return rig.with_cameras(cams)


def export_calibration(rig: Rig, out: Path) -> list[Path]:
    """Write the rig's calibration: ``*.toml`` -> Anipose, otherwise a folder of OpenCV ``<cam>.yml``."""
    models = {c.id: c.calibration for c in rig.cameras if c.calibration is not None}
    if not models:
        raise ConfigError(f"rig {rig.name!r} has no calibrated camera")
    if out.suffix == ".toml":
        write_anipose(out, {k: replace(m, image_size=rig.camera(k).resolution) for k, m in models.items()})
        return [out]
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, m in models.items():
        p = out / f"{k}.yml"
        write_opencv(p, replace(m, image_size=rig.camera(k).resolution))
        paths.append(p)
    return paths
