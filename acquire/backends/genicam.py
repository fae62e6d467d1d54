"""GenICam cameras through harvesters and a GenTL producer (.cti), e.g. the Viky simulator.

Traps handled here (docs/dependencies.md): a buffer's data is a view the producer overwrites once
the buffer is re-queued, so the image is copied inside the ``with fetch(...)`` block; ``fetch``
always gets a timeout; ``Harvester.create`` replaces the SIGINT handler, which is restored; frame-id
gaps are device drops (in OldestFirst mode a stall shows only that way); run one process per
camera, because a thread sitting in ``fetch`` delays the others' threads.

Settings are applied where the node exists; a missing node is reported once in ``notes``
(and stats), except where the mode depends on it (hardware trigger without TriggerMode is an error).
"""

from __future__ import annotations

import math
import os
import signal
import time
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from cagecap.acquire.backends.base import NAN, CameraSource, Capabilities, CaptureClock, CapturedFrame, stamp
from cagecap.core.errors import AcquisitionError, ConfigError
from cagecap.core.rig import CameraConfig, SyncConfig

POLL_S = 0.0005  # sleep between buffer polls (releases the GIL); adds at most this latency
VIKY = "viky"  # `cti: viky` = the simulator shipped inside the genicam wheel


def viky_cti() -> Path:
    import genicam

    return Path(genicam.__file__).parent / "viky.cti"


def find_cti(option: str | None) -> list[Path]:
    """The producer file(s): the rig's ``source.cti`` (a path or ``viky``), else GENICAM_GENTL64_PATH."""
    if option:
        path = viky_cti() if option == VIKY else Path(option).expanduser()
        if not path.is_file():
            raise ConfigError(f"source.cti: GenTL producer {path} does not exist")
        return [path]
    found: list[Path] = []
    for folder in os.environ.get("GENICAM_GENTL64_PATH", "").split(os.pathsep):
        if folder and Path(folder).is_dir():
            found.extend(sorted(Path(folder).glob("*.cti")))
    if not found:
        raise ConfigError("source.cti: no GenTL producer; set source.cti in the rig (a .cti path or 'viky') "
                          "or GENICAM_GENTL64_PATH to the folder of your camera vendor's .cti")
    return found


_CHANNELS = {"RGB8": 3, "BGR8": 3, "RGBa8": 4, "BGRa8": 4}


def to_image(data: np.ndarray, width: int, height: int, pixel_format: str) -> np.ndarray:
    """A GenTL component's 1-D data -> an owned copy in the pixel format's layout, as detect/ expects it.

    Mono8/Bayer (H, W) uint8; Mono10/12/16 (H, W) uint16; RGB8/BGR8 (H, W, 3); RGBa8/BGRa8 (H, W, 4).
    """
    if pixel_format in ("Mono10", "Mono12", "Mono16"):
        return data.view(np.uint16).reshape(height, width).copy()
    ch = _CHANNELS.get(pixel_format, 1)
    shape = (height, width) if ch == 1 else (height, width, ch)
    if data.size != math.prod(shape):
        raise AcquisitionError(f"a {pixel_format} buffer of {data.size} bytes does not hold {width}x{height}")
    return data.reshape(shape).copy()


class GenICamSource(CameraSource):
    """One GenICam device.  ``sync`` decides TriggerMode; without TriggerSoftware the worker emulates it."""

    def __init__(self, config: CameraConfig, fps: float, sync: SyncConfig):
        super().__init__(config, fps)
        self.sync = sync
        opts = dict(config.source)
        self.opts = opts
        self.fetch_timeout_s = float(opts.get("fetch_timeout_ms", 200)) / 1000
        self._h: Any = None
        self._ia: Any = None
        self._last_id: int | None = None
        self._first_id: int | None = None
        self._underrun0 = 0
        self._trigger_node: Any = None
        self._info: dict[str, str] = {}
        self._clock: CaptureClock | None = None
        self._started = False

    # -- lifecycle -------------------------------------------------------------------------------
    def open(self) -> None:
        from harvesters.core import Harvester

        ctis = find_cti(self.opts.get("cti"))
        self._h = Harvester()
        try:
            for cti in ctis:
                self._h.add_file(str(cti), check_existence=True)
            self._h.update()
            infos = self._h.device_info_list
            matches = [d for d in infos if _matches(d, self._search_key())]
            if not matches:
                avail = ", ".join(f"{_info(d, 'id_')} (serial {_info(d, 'serial_number')}, model {_info(d, 'model')})"
                                  for d in infos) or "none"
                raise AcquisitionError(f"camera {self.camera_id}: no GenICam device matches {self._search_key()} "
                                       f"in {', '.join(map(str, ctis))}; devices found: {avail}")
            self._info = {k: _info(matches[0], g) for k, g in (("device_id", "id_"), ("serial", "serial_number"),
                                                                ("model", "model"), ("vendor", "vendor"))}
            previous = signal.getsignal(signal.SIGINT)
            try:
                self._ia = self._h.create(matches[0])
            finally:
                signal.signal(signal.SIGINT, previous)  # harvesters replaced it (and swallows Ctrl-C)
        except AcquisitionError:
            self.close()
            raise
        except Exception as exc:  # genicam raises its own tree; translate at the edge
            self.close()
            raise AcquisitionError(f"camera {self.camera_id}: cannot open GenICam device: {exc}") from exc
        self._ia.num_buffers = int(self.opts.get("num_buffers", 8))
        self._ia.timeout_period_on_update_event_data_call = 0  # ms: never wait inside the binding
        self._configure_device()

    def _search_key(self) -> dict[str, str] | None:
        names = {"device_id": "id_", "serial": "serial_number", "user_id": "user_defined_name",
                 "model": "model", "vendor": "vendor"}
        key = {g: str(self.opts[k]) for k, g in names.items() if k in self.opts}
        return key or None

    def close(self) -> None:
        if self._ia is not None:
            try:
                self._ia.destroy()
            finally:
                self._ia = None
        if self._h is not None:
            self._h.reset()
            self._h = None

    def start(self) -> None:
        self._last_id = None
        self._first_id = None
        self._underrun0 = self._stream_info("num_underrun")
        try:
            self._ia.start()
        except Exception as exc:
            raise AcquisitionError(f"camera {self.camera_id}: AcquisitionStart failed: {exc}") from exc
        self._started = True
        if self._clock is not None:
            self._clock.reset()

    def stop(self) -> None:
        if self._ia is not None and self._started:
            self._ia.stop()
        self._started = False

    # -- settings --------------------------------------------------------------------------------
    def _nodes(self) -> Any:
        return self._ia.remote_device.node_map

    def _set(self, name: str, value: Any, required: bool = False) -> bool:
        nodes = self._nodes()
        if not nodes.has_node(name):
            msg = f"camera {self.camera_id}: the device has no {name} node; {name}={value} not applied"
            if required:
                raise AcquisitionError(msg)
            self.notes.append(msg)
            return False
        try:
            getattr(nodes, name).value = value
        except Exception as exc:
            msg = f"camera {self.camera_id}: cannot set {name}={value}: {exc}"
            if required:
                raise AcquisitionError(msg) from exc
            self.notes.append(msg)
            return False
        return True

    def _configure_device(self) -> None:
        c = self.config
        self._set("PixelFormat", c.pixel_format, required=True)
        self._set("Width", int(c.resolution[0]), required=True)
        self._set("Height", int(c.resolution[1]), required=True)
        for node, key in (("OffsetX", "offset_x"), ("OffsetY", "offset_y")):
            if key in self.opts:
                self._set(node, int(self.opts[key]))
        if c.exposure_us is not None:
            self._set("ExposureTime", float(c.exposure_us))
        if c.gain_db is not None:
            self._set("Gain", float(c.gain_db))
        nodes = self._nodes()
        has_trigger = nodes.has_node("TriggerMode")
        has_soft = nodes.has_node("TriggerSoftware")
        mode = self.sync.mode
        if mode == "hardware":
            if not has_trigger:
                raise AcquisitionError(f"camera {self.camera_id}: sync mode 'hardware' needs TriggerMode, which "
                                       "this device lacks; use sync.mode software or freerun")
            if nodes.has_node("TriggerSelector"):
                self._set("TriggerSelector", "FrameStart")
            self._set("TriggerMode", "On", required=True)
            self._set("TriggerSource", str(self.opts.get("trigger_source", self.sync.trigger_line)), required=True)
            if "trigger_activation" in self.opts:
                self._set("TriggerActivation", str(self.opts["trigger_activation"]))
        elif mode == "software" and has_trigger and has_soft:
            if nodes.has_node("TriggerSelector"):
                self._set("TriggerSelector", "FrameStart")
            self._set("TriggerMode", "On", required=True)
            self._set("TriggerSource", "Software", required=True)
            self._trigger_node = nodes.TriggerSoftware
        else:
            if has_trigger:
                self._set("TriggerMode", "Off")
        # Emulated software trigger: the device free-runs faster than the rig and the worker takes the
        # first frame after each trigger, so the rate must exceed the rig's.
        if mode == "software" and self._trigger_node is None:
            rate = self.opts.get("acquisition_frame_rate", min(4 * self.fps, self._max_rate()))
        else:
            rate = self.fps if mode == "freerun" else None
        if rate is not None and mode != "hardware":
            if nodes.has_node("AcquisitionFrameRateEnable"):
                self._set("AcquisitionFrameRateEnable", True)
            if self._set("AcquisitionFrameRate", float(rate)) and mode == "software" and self._trigger_node is None:
                # emulated trigger: capture times from frame ids at the device rate (no device clock on our host)
                self._clock = CaptureClock(float(rate))
        if "buffer_mode" in self.opts:
            ds = self._ia._data_streams[0].node_map  # harvesters exposes no public handle for this node map
            if ds.has_node("StreamBufferHandlingMode"):
                ds.StreamBufferHandlingMode.value = str(self.opts["buffer_mode"])
            else:
                self.notes.append(f"camera {self.camera_id}: no StreamBufferHandlingMode; buffer_mode ignored")
        if self.opts.get("chunk_data") and nodes.has_node("ChunkModeActive"):
            self._set("ChunkModeActive", True)
        self.capabilities = Capabilities(
            software_trigger=self._trigger_node is not None, hardware_trigger=has_trigger,
            settable=tuple(k for k, n in (("exposure_us", "ExposureTime"), ("gain_db", "Gain"),
                                          ("fps", "AcquisitionFrameRate")) if nodes.has_node(n)),
            device_timestamps=False, paced=True)

    def _max_rate(self) -> float:
        try:
            return float(self._nodes().AcquisitionFrameRate.max)
        except Exception:  # no such node, or no maximum
            return 4 * self.fps

    def configure(self, settings: Mapping[str, Any]) -> dict[str, str]:
        names = {"exposure_us": "ExposureTime", "gain_db": "Gain", "fps": "AcquisitionFrameRate"}
        out = {}
        for k, val in settings.items():
            if k not in names:
                out[k] = "unknown setting"
                continue
            n0 = len(self.notes)
            out[k] = "ok" if self._set(names[k], float(val)) else self.notes[n0:][-1]
        return out

    def fire_trigger(self, number: int = -1) -> None:
        if self._trigger_node is None:
            super().fire_trigger(number)
        self._trigger_node.execute()

    def temperature_c(self) -> float | None:
        nodes = self._nodes() if self._ia is not None else None
        if nodes is not None and nodes.has_node("DeviceTemperature"):
            try:
                return float(nodes.DeviceTemperature.value)
            except Exception:  # some devices expose the node but refuse reads while streaming
                return None
        return None

    def _stream_info(self, name: str) -> int:
        try:
            return int(getattr(self._ia._data_streams[0], name))
        except Exception:  # NotAvailable on producers that do not count it
            return 0

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d.update(self._info)
        return d

    # -- frames ----------------------------------------------------------------------------------
    def read(self, timeout_s: float) -> CapturedFrame | None:
        buf = self._poll(min(timeout_s, self.fetch_timeout_s))
        if buf is None:
            return None
        try:
            comp = buf.payload.components[0]
            # copy now: the producer reuses this memory as soon as the buffer is queued again
            image = to_image(comp.data, int(comp.width), int(comp.height), self.config.pixel_format)
            frame_id = int(buf.frame_id)
            dev_ns = _timestamp_ns(buf)
            exposure = NAN
            if self.opts.get("chunk_data"):  # harvesters updates the chunk nodes from this buffer
                nodes = self._nodes()
                exposure = _chunk(nodes, "ChunkExposureTime")
                if dev_ns < 0:
                    chunk_ts = _chunk(nodes, "ChunkTimestamp")  # device ticks; ns on GigE Vision 2 / USB3
                    dev_ns = int(chunk_ts) if chunk_ts == chunk_ts and chunk_ts > 0 else -1
        except AcquisitionError:
            raise
        except Exception as exc:
            raise AcquisitionError(f"camera {self.camera_id}: cannot read buffer: {exc}") from exc
        finally:
            buf.queue()
        if self._first_id is None:
            self._first_id = frame_id
        lost = 0 if self._last_id is None else max(0, frame_id - self._last_id - 1)
        self._last_id = frame_id
        underrun = self._stream_info("num_underrun")
        if underrun > self._underrun0:
            # no free buffer: the producer lost these frames and their ids; count them once, as host drops
            self.host_drops += underrun - self._underrun0
            lost = max(0, lost - (underrun - self._underrun0))
            self._underrun0 = underrun
        if np.isnan(exposure) and self.config.exposure_us is not None:
            exposure = float(self.config.exposure_us)
        f = stamp(image, frame_id - self._first_id, device_ns=dev_ns, exposure_us=exposure,
                  lost_before=lost, device_frame_id=frame_id)
        if self._clock is not None:
            f = replace(f, capture_monotonic_ns=self._clock.capture_ns(frame_id, f.host_monotonic_ns))
        return f


    def _poll(self, timeout_s: float) -> Any:
        """Wait for a buffer without holding the GIL: short non-blocking tries with sleeps between.

        harvesters' blocking fetch keeps the GIL inside the binding, which stalls this process's
        detection thread by 5-30 ms per frame (measured; harvesters #508).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                buf = self._ia.try_fetch(timeout=1e-4)
            except Exception as exc:
                raise AcquisitionError(f"camera {self.camera_id}: fetch failed: {exc}") from exc
            if buf is not None:
                return buf
            if time.monotonic() >= deadline:
                return None
            time.sleep(POLL_S)


def _info(d: Any, attr: str) -> str:
    try:
        return str(getattr(d, attr))
    except Exception:  # e.g. Viky: user_defined_name raises NotAvailable
        return ""


def _matches(d: Any, key: dict[str, str] | None) -> bool:
    return key is None or all(_info(d, attr) == val for attr, val in key.items())


def _timestamp_ns(buf: Any) -> int:
    try:
        ts = int(buf.timestamp_ns)
    except Exception:  # Viky and others: NotAvailable
        return -1
    return ts if ts > 0 else -1


def _chunk(nodes: Any, name: str) -> float:
    try:
        return float(getattr(nodes, name).value) if nodes.has_node(name) else NAN
    except Exception:
        return NAN
