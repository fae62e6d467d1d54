"""LabStreamingLayer outlets (pylsl) of cagecap's 3D frames: one sample per frame.

- ``<rig> markers`` (type ``Mocap``, float32, nominal rate = the rig's fps).  Channel 0 is ``frame``,
  the frame number (exact in float32 up to 2^24).  With an actor model the other channels are the
  model's labels, three each: ``<label>_X``, ``<label>_Y``, ``<label>_Z`` (mm; NaN
  while the marker is missing).  Without a model they are ``slots`` slots of four: ``slot<k>_id``,
  ``slot<k>_X``, ``_Y``, ``_Z``: the frame's markers in id order, the rest NaN (id -1).
- ``<rig> rigid bodies`` (type ``Mocap``, float32), only when the model defines rigid bodies: per body
  ``<name>_X``, ``_Y``, ``_Z`` (mm), ``_QW``, ``_QX``, ``_QY``, ``_QZ``, ``_valid`` (1 = posed).

Each channel is described in the stream's XML (``channels/channel/label, unit, type``).  A sample's
timestamp is the frame's exposure time on LSL's clock (``local_clock() - age of exposure_ns``).

``loopback_only`` (the default) writes an LSL configuration that keeps discovery on this machine
(``ResolveScope = machine``, peers 127.0.0.1, no IPv6) unless ``LSLAPICFG`` is already set: LSL's own
default queries the local network by multicast.  Inlets in other processes need the same setting
(the file's path is in ``LSLAPICFG`` after the first outlet is made).
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from cagecap.core.errors import ConfigError
from cagecap.track.natnet import FrameData, Scene, body_poses

LOOPBACK_CFG = """[ports]
IPv6 = disable
[multicast]
ResolveScope = machine
MachineAddresses = {127.0.0.1}
LinkAddresses = {}
SiteAddresses = {}
OrganizationAddresses = {}
GlobalAddresses = {}
KnownPeers = {127.0.0.1}
"""


@dataclass(frozen=True)
class LslConfig:
    slots: int = 64                  # marker slots without a model
    loopback_only: bool = True
    source_id: str = "cagecap"


def loopback_config() -> str:
    """Point LSLAPICFG at a machine-only LSL configuration (unless set); returns its path."""
    if os.environ.get("LSLAPICFG"):
        return os.environ["LSLAPICFG"]
    path = Path(tempfile.gettempdir()) / f"cagecap-lsl-{os.getuid()}.cfg"
    if not path.is_file() or path.read_text() != LOOPBACK_CFG:
        path.write_text(LOOPBACK_CFG)
    os.environ["LSLAPICFG"] = str(path)
    return str(path)


def _outlet(pylsl: Any, name: str, labels: list[str], units: list[str], kinds: list[str], fps: float,
            source_id: str) -> Any:
    info = pylsl.StreamInfo(name, "Mocap", len(labels), fps, pylsl.cf_float32, source_id)
    chans = info.desc().append_child("channels")
    for lab, unit, kind in zip(labels, units, kinds):
        ch = chans.append_child("channel")
        ch.append_child_value("label", lab)
        ch.append_child_value("unit", unit)
        ch.append_child_value("type", kind)
    info.desc().append_child("acquisition").append_child_value("manufacturer", "cagecap")
    return pylsl.StreamOutlet(info)


class LslOutlets:
    """The markers outlet and (with rigid bodies) the rigid-body outlet; ``push(frame)`` per frame."""

    def __init__(self, cfg: LslConfig, scene: Scene, fps: float, rig: str = "cagecap"):
        if cfg.loopback_only:
            loopback_config()
        try:
            import pylsl
        except (ImportError, RuntimeError) as exc:  # RuntimeError: pylsl without its liblsl
            raise ConfigError(f"--lsl needs pylsl with liblsl (pip install pylsl): {exc}") from exc
        self._pylsl = pylsl
        self.scene = scene
        self.cfg = cfg
        if scene.labels:
            self.labels = [f"{lab}_{a}" for lab in scene.labels for a in "XYZ"]
            units, kinds = ["mm"] * len(self.labels), ["Position" + a for _ in scene.labels for a in "XYZ"]
        else:
            parts = ("id", "X", "Y", "Z")
            self.labels = [f"slot{k}_{a}" for k in range(cfg.slots) for a in parts]
            units = ["none" if a == "id" else "mm" for _ in range(cfg.slots) for a in parts]
            kinds = ["MarkerID" if a == "id" else "Position" + a for _ in range(cfg.slots) for a in parts]
        self.labels, units, kinds = ["frame", *self.labels], ["none", *units], ["FrameNumber", *kinds]
        self.markers = _outlet(pylsl, f"{rig} markers", self.labels, units, kinds, fps, f"{cfg.source_id}-markers")
        self.bodies = None
        self.body_labels: list[str] = []
        if scene.bodies:
            pose = ("X", "Y", "Z", "QW", "QX", "QY", "QZ", "valid")
            self.body_labels = [f"{b.get('name')}_{p}" for b in scene.bodies for p in pose]
            bunits = ["mm" if p in "XYZ" else "none" for _ in scene.bodies for p in pose]
            self.bodies = _outlet(pylsl, f"{rig} rigid bodies", self.body_labels, bunits,
                                  [p for _ in scene.bodies for p in pose], fps, f"{cfg.source_id}-rigid")
        self._index = {lab: i for i, lab in enumerate(scene.labels)}
        self.samples = 0

    def marker_sample(self, fd: FrameData) -> np.ndarray:
        """(channels,) float32 of one frame (layout above)."""
        K = int(fd.ids.size)
        xyz = np.asarray(fd.xyz_mm, np.float64).reshape(K, 3)
        if self.scene.labels:
            out = np.full((len(self.scene.labels), 3), np.nan, np.float32)
            for k, lab in enumerate(fd.labels):
                i = self._index.get(lab)
                if i is not None:
                    out[i] = xyz[k]
            return np.r_[np.float32(fd.frame), out.reshape(-1)]
        S = self.cfg.slots
        out = np.full((S, 4), np.nan, np.float32)
        out[:, 0] = -1
        order = np.argsort(fd.ids, kind="stable")[:S]
        out[: order.size, 0] = np.asarray(fd.ids)[order]
        out[: order.size, 1:] = xyz[order]
        return np.r_[np.float32(fd.frame), out.reshape(-1)]

    def body_sample(self, fd: FrameData) -> np.ndarray:
        """(8 B,) float32: per body x, y, z mm, qw, qx, qy, qz, valid."""
        t, q, _, ok = body_poses(fd, self.scene.bodies)
        return np.concatenate([t, q, ok[:, None].astype(float)], axis=1).astype(np.float32).reshape(-1)

    def push(self, fd: FrameData) -> None:
        age_s = (time.time_ns() - fd.exposure_ns) / 1e9 if fd.exposure_ns > 0 else 0.0
        ts = self._pylsl.local_clock() - max(0.0, age_s)
        # a (1, C) float32 chunk goes to liblsl as one buffer (push_sample converts channel by channel)
        self.markers.push_chunk(self.marker_sample(fd)[None, :], ts)
        if self.bodies is not None:
            self.bodies.push_chunk(self.body_sample(fd)[None, :], ts)
        self.samples += 1

    def close(self) -> None:
        # outlets unregister when collected; drop the references now
        self.markers = None
        self.bodies = None
