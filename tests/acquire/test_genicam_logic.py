"""GenICam logic Viky cannot exercise (it has no trigger nodes and never drops): a fake harvesters
acquirer with trigger nodes, frame-id gaps and a host-buffer underrun."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from cagecap.acquire.backends.genicam import GenICamSource
from cagecap.core.errors import AcquisitionError
from cagecap.core.rig import SyncConfig, rig_from_dict

pytestmark = pytest.mark.timeout(30)


class Node:
    def __init__(self, value: Any = None):
        self.value = value
        self.executed = 0
        self.max = 500.0

    def execute(self) -> None:
        self.executed += 1


class NodeMap:
    def __init__(self, names: list[str]):
        self._nodes = {n: Node() for n in names}

    def has_node(self, name: str) -> bool:
        return name in self._nodes

    def __getattr__(self, name: str) -> Node:
        try:
            return self.__dict__["_nodes"][name]
        except KeyError:
            raise AttributeError(name) from None


class Buffer:
    def __init__(self, frame_id: int, w: int, h: int):
        data = np.full(w * h, frame_id % 256, np.uint8)
        self.payload = SimpleNamespace(components=[SimpleNamespace(data=data, width=w, height=h)])
        self.frame_id = frame_id
        self.timestamp_ns = 1_000_000 * frame_id
        self.queued = False

    def queue(self) -> None:
        self.queued = True
        self.payload.components[0].data[:] = 255  # the producer reuses the memory


class Acquirer:
    def __init__(self, nodes: list[str], ids: list[int], underrun_after: dict[int, int]):
        self.remote_device = SimpleNamespace(node_map=NodeMap(nodes))
        self.stream = SimpleNamespace(node_map=NodeMap(["StreamBufferHandlingMode"]), num_underrun=0)
        self._data_streams = [self.stream]
        self.ids, self.underrun_after = list(ids), underrun_after
        self.buffers: list[Buffer] = []

    def try_fetch(self, timeout: float) -> Buffer | None:
        if not self.ids:
            return None
        fid = self.ids.pop(0)
        self.stream.num_underrun = self.underrun_after.get(fid, self.stream.num_underrun)
        b = Buffer(fid, 64, 48)
        self.buffers.append(b)
        return b

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass


NODES = ["PixelFormat", "Width", "Height", "ExposureTime", "Gain", "AcquisitionFrameRate", "TriggerSelector",
         "TriggerMode", "TriggerSource", "TriggerActivation", "TriggerSoftware", "DeviceTemperature"]


def _source(mode: str, nodes: list[str], ids: list[int] = (), underrun: dict[int, int] | None = None,
            **source: Any) -> tuple[GenICamSource, Acquirer]:
    rig = rig_from_dict({"name": "g", "fps": 120, "cameras": [{
        "id": "c1", "backend": "genicam", "resolution": [64, 48], "exposure_us": 400, "gain_db": 2,
        "source": {"cti": "viky", **source}}]})
    src = GenICamSource(rig.cameras[0], rig.fps, replace(SyncConfig(), mode=mode, trigger_line="Line3"))
    ia = Acquirer(nodes, list(ids), underrun or {})
    src._ia = ia
    src._configure_device()
    return src, ia


def test_hardware_trigger_configuration() -> None:
    src, ia = _source("hardware", NODES, trigger_activation="RisingEdge")
    n = ia.remote_device.node_map
    assert (n.TriggerSelector.value, n.TriggerMode.value, n.TriggerSource.value) == ("FrameStart", "On", "Line3")
    assert n.TriggerActivation.value == "RisingEdge"
    assert n.ExposureTime.value == 400.0 and n.Gain.value == 2.0
    assert n.AcquisitionFrameRate.value is None  # the sync generator sets the rate
    assert src.capabilities.hardware_trigger and not src.capabilities.software_trigger
    assert src.notes == []
    with pytest.raises(AcquisitionError, match="TriggerMode"):
        _source("hardware", [x for x in NODES if not x.startswith("Trigger")])


def test_native_software_trigger_and_free_run() -> None:
    src, ia = _source("software", NODES)
    n = ia.remote_device.node_map
    assert (n.TriggerMode.value, n.TriggerSource.value) == ("On", "Software")
    assert src.capabilities.software_trigger
    src.fire_trigger(7)
    assert n.TriggerSoftware.executed == 1
    src, ia = _source("freerun", NODES)
    assert ia.remote_device.node_map.TriggerMode.value == "Off"
    assert ia.remote_device.node_map.AcquisitionFrameRate.value == 120.0
    # no trigger nodes: emulated, free-running faster than the rig (4x, capped at the device maximum)
    src, ia = _source("software", ["PixelFormat", "Width", "Height", "AcquisitionFrameRate"])
    assert not src.capabilities.software_trigger
    assert ia.remote_device.node_map.AcquisitionFrameRate.value == 480.0
    assert any("ExposureTime" in x for x in src.notes) and any("Gain" in x for x in src.notes)


def test_frame_id_gaps_are_device_drops_and_underruns_host_drops() -> None:
    # ids 1..12 with 4, 5 lost on the device and 9, 10 lost to a host-buffer underrun (num_underrun 0 -> 2)
    src, ia = _source("freerun", NODES, ids=[1, 2, 3, 6, 7, 8, 11, 12], underrun={11: 2})
    src.start()
    frames = [src.read(0.05) for _ in range(8)]
    assert src.read(0.01) is None
    assert [f.sequence for f in frames] == [0, 1, 2, 5, 6, 7, 10, 11]
    assert [f.lost_before for f in frames] == [0, 0, 0, 2, 0, 0, 0, 0]  # the underrun is not counted twice
    assert src.host_drops == 2
    assert [f.device_timestamp_ns for f in frames[:2]] == [1_000_000, 2_000_000]
    assert all(b.queued for b in ia.buffers)  # every buffer went back to the producer
    assert int(frames[3].image[0, 0]) == 6  # copied before re-queueing (the producer overwrote with 255)
    assert src.temperature_c() is None  # node exists but holds no number here
