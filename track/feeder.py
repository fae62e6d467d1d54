"""The --blobs replay feeder: every camera of a recorded session from one process, one BlobSet per frame.

A ``cagecap replay --blobs`` has nothing to decode or detect, so eight capture workers (threads
reading, queueing, accounting, encoding and sending a packet each per frame, all under the
replaying process's one GIL) cost more than the tracker itself.  :class:`BlobFeeder` (one spawned
process, so its parsing and sending run on the other core, beside the tracker) reads each
camera's frames.csv + blobs.csv once, and for every recorded frame number (in order) sends one
:class:`~cagecap.core.wire.BlobSet` holding the packets of exactly the cameras that recorded it,
through a real ZeroMQ PUSH socket into the tracker's PULL: the wire, the decoder and the frame
assembly are the live ones.  Each camera's packet is what its file-backend worker would have sent
(the recorded frame number and ``timestamp_ns`` as the device clock, ``exposure_us``,
``FLAG_REPLAY``, ``FLAG_GAP_BEFORE`` after frames missing from its frames.csv), so the tracker's
outputs are the same byte for byte.

Flow control: at most ``window`` frames are in flight (sent and not yet handled by the tracker;
:meth:`BlobFeeder.consumed` counts the handled frames in shared memory), so a long take is never all
in memory and nothing is ever dropped.  Per camera it reports what a worker's heartbeat would say
(:meth:`BlobFeeder.stats`: frames, frames sent, device drops = the recorded gaps, an error).

Not here: the tracker (track.service), the replay around it (track.replay).
"""

from __future__ import annotations

import json
import math
import signal
import socket
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np
import zmq
from cagecap.core import wire
from cagecap.core.blobs import BLOB_DTYPE
from cagecap.core.errors import CagecapError, SessionError
from cagecap.core.orphans import set_parent_death_signal
from cagecap.core.session import SessionReader, blob_array, csv_lines, parse_csv_lines

FEEDER_EXIT_OK, FEEDER_EXIT_ERROR = 0, 3  # the exit codes of a replay worker


@dataclass(frozen=True)
class FeederPlan:
    """What is sent, precomputed: per frame (F, in order) the cameras that recorded it and their rows.

    ``frames`` (F,) int64 frame numbers; ``cams[j]`` / ``rows[j]`` the camera indices (rig order of
    ``camera_ids``) and each one's row in its frames.csv; per camera ``timestamps_ns``, ``exposure_us``,
    ``flags`` (per row) and ``blobs`` with ``offsets`` (row i's blobs are ``blobs[off[i]:off[i + 1]]``).
    """

    camera_ids: tuple[str, ...]
    frames: np.ndarray
    cams: tuple[tuple[int, ...], ...]
    rows: tuple[tuple[int, ...], ...]
    timestamps_ns: tuple[list[int], ...]
    exposure_us: tuple[list[float], ...]
    flags: tuple[list[int], ...]
    blobs: tuple[np.ndarray, ...]
    offsets: tuple[list[int], ...]


@dataclass(frozen=True)
class _Take:
    """One camera prepared for chunks: its frames.csv rows and its blobs.csv lines with their frames."""

    frames: np.ndarray          # (R,) increasing frame numbers of frames.csv
    timestamps_ns: list[int]
    exposure_us: list[float]
    flags: list[int]
    path: Path
    header: list[str]
    lines: list[str]            # blobs.csv rows as text, in ascending frame order (``line_frames``)
    line_frames: np.ndarray
    parsed: tuple[np.ndarray, np.ndarray] | None  # a file not in frame order: parsed whole and sorted


def _prepare(reader: SessionReader, cam: str) -> tuple[_Take, int]:
    """A camera's take for chunked parsing, and the frames its frames.csv lacks between rows."""
    take = reader.camera(cam)
    fr = take.frames
    if fr.size > 1 and not np.all(np.diff(fr) > 0):
        raise SessionError(f"{take.folder / 'frames.csv'}: frame numbers are not increasing")
    gap = np.zeros(fr.size, np.int64)
    gap[1:] = np.maximum(0, np.diff(fr) - 1)  # frames missing before a row: the worker's lost_before
    flags = np.where(gap > 0, wire.FLAG_REPLAY | wire.FLAG_GAP_BEFORE, wire.FLAG_REPLAY).tolist()
    ex = take.columns.get("exposure_us")
    expo = [math.nan] * fr.size if ex is None else np.asarray(ex, np.float64).tolist()
    path = take.blobs_path()
    header, lines = csv_lines(path)
    parsed = None
    try:  # the frame field of every line only: a file in frame order is parsed chunk by chunk
        fi = header.index("frame")
        lf = np.array([ln.split(",", fi + 1)[fi] for ln in lines], np.float64).astype(np.int64)
        ordered = bool(lf.size < 2 or np.all(np.diff(lf) >= 0))
    except (ValueError, IndexError):
        ordered, lf = False, np.zeros(0, np.int64)
    if not ordered:  # parsed whole now (a malformed file raises here, naming its row)
        rf, arr = blob_array(path, header, parse_csv_lines(path, header, lines))
        order = np.argsort(rf, kind="stable")
        parsed = (rf[order], arr[order])
    return _Take(fr, take.timestamps_ns.tolist(), expo, flags, path, header, lines, lf, parsed), int(gap.sum())


def plan_chunks(reader: SessionReader, camera_ids: Sequence[str], first: int = 32,
                per_chunk: int = 256) -> tuple[tuple[int, ...], np.ndarray, Iterator[FeederPlan]]:
    """The session's cameras -> (per camera the recorded gaps, every frame number, the plans of
    successive chunks of frames: ``first`` frames, then ``per_chunk`` at a time).  Each chunk's blobs.csv
    lines are parsed when it is planned, so the first frames go out before the files are all read."""
    prepared = [_prepare(reader, cam) for cam in camera_ids]
    takes = [t for t, _ in prepared]
    frames = np.unique(np.concatenate([t.frames for t in takes])) if takes else np.zeros(0, np.int64)
    cuts = [0, *range(min(first, frames.size), frames.size, per_chunk), frames.size] if frames.size else [0]

    def chunks() -> Iterator[FeederPlan]:
        for a, b in zip(cuts, cuts[1:]):
            if b > a:
                yield _chunk(tuple(camera_ids), takes, frames[a:b])

    return tuple(lost for _, lost in prepared), frames, chunks()


def _chunk(camera_ids: tuple[str, ...], takes: list[_Take], frames: np.ndarray) -> FeederPlan:
    """The plan of ``frames`` (consecutive frame numbers of the take, ascending)."""
    lo, hi = int(frames[0]), int(frames[-1]) + 1
    ts, expo, flags, blobs, offs, index = [], [], [], [], [], []
    for t in takes:
        r0, r1 = np.searchsorted(t.frames, [lo, hi])
        if t.parsed is not None:
            rf, arr = t.parsed
            l0, l1 = np.searchsorted(rf, [lo, hi])
            rf, arr = rf[l0:l1], arr[l0:l1]
        else:
            l0, l1 = np.searchsorted(t.line_frames, [lo, hi])
            rf, arr = blob_array(t.path, t.header, parse_csv_lines(t.path, t.header, t.lines[l0:l1]))
        fr = t.frames[r0:r1]
        a, b = np.searchsorted(rf, fr, "left"), np.searchsorted(rf, fr, "right")
        keep = np.concatenate([np.arange(x, y) for x, y in zip(a.tolist(), b.tolist())]) if fr.size else a
        blobs.append(np.ascontiguousarray(arr[keep.astype(np.int64)]))  # rows of frames not in frames.csv: unused
        offs.append(np.concatenate([[0], np.cumsum(b - a)]).tolist())
        ts.append(t.timestamps_ns[r0:r1])
        expo.append(t.exposure_us[r0:r1])
        flags.append(t.flags[r0:r1])
        index.append({int(f): i for i, f in enumerate(fr.tolist())})
    cams = tuple(tuple(k for k in range(len(index)) if f in index[k]) for f in frames.tolist())
    rows = tuple(tuple(index[k][f] for k in ks) for f, ks in zip(frames.tolist(), cams))
    return FeederPlan(camera_ids, frames, cams, rows, tuple(ts), tuple(expo), tuple(flags), tuple(blobs),
                      tuple(offs))


class BlobFeeder:
    """The feeder as a spawned process (the interface of a replay worker that replay uses: ``start``,
    ``is_alive``, ``join``, ``terminate``, ``exitcode``).  It imports, parses the session and sends on
    the other core while the tracker's process sets itself up and loads its kernels; ``connect(endpoint)``
    tells it where the tracker's PULL is, once bound.  ``consumed()`` must be called once per frame
    the tracker handled (it opens the window); ``stats()`` after it ended.
    """

    def __init__(self, reader: SessionReader, camera_ids: Sequence[str], result_path: str | Path,
                 window: int = 256):
        import multiprocessing as mp
        import threading

        # forked while this process has one thread (replay starts the feeder before anything else: no
        # lock can be held by a thread the child lacks), so the child has the modules and ``reader``
        # already and sends within milliseconds; spawned (imports, the session read again) otherwise
        forked = threading.active_count() == 1
        spawn: Any = mp.get_context("fork" if forked else "spawn")
        self.camera_ids = tuple(camera_ids)
        self.window = max(2, window)
        self.result_path = Path(result_path)
        self._done = spawn.Value("q", 0, lock=False)  # frames handled: written by the tracker only
        self._stop = spawn.Event()
        self._endpoint, send = spawn.Pipe(duplex=False)
        self._send_endpoint = send
        self._proc = spawn.Process(target=_feeder_main, name="replay-feeder", daemon=True,
                                   args=(reader if forked else str(reader.path), self.camera_ids, self._endpoint,
                                         self.window, self._done, self._stop, str(self.result_path)))
        self._result: dict | None = None

    def start(self) -> None:
        self._proc.start()

    def connect(self, endpoint: str) -> None:
        self._send_endpoint.send(endpoint)

    def consumed(self) -> None:
        self._done.value += 1

    def is_alive(self) -> bool:
        return self._proc.is_alive()

    def join(self, timeout: float | None = None) -> None:
        self._proc.join(timeout)

    def terminate(self) -> None:
        self._stop.set()
        self._send_endpoint.send("")  # a feeder still waiting for the endpoint ends too

    @property
    def exitcode(self) -> int | None:
        return self._proc.exitcode

    @property
    def result(self) -> dict:
        """What the feeder wrote when it ended: per camera the packets sent, the recorded gaps, an error."""
        if self._result is None:
            try:
                self._result = json.loads(self.result_path.read_text())
            except (OSError, ValueError):
                return {"sent": [0] * len(self.camera_ids), "device_lost": [0] * len(self.camera_ids),
                        "last_frame": -1, "error": ""}
        return self._result

    @property
    def error(self) -> str:
        return str(self.result.get("error", ""))

    def stats(self) -> dict[str, wire.WorkerStats]:
        """Per camera what its worker's last heartbeat would say (the replay report's ``worker`` and
        device drops)."""
        r = self.result
        host, now = socket.gethostname(), time.time_ns()
        state = wire.WorkerState.ERROR if r["error"] or self.exitcode else wire.WorkerState.STOPPED
        out = {}
        for k, cam in enumerate(self.camera_ids):
            out[cam] = wire.WorkerStats(
                camera_id=cam, seq=1, time_ns=now, state=state.value, frames=r["sent"][k], frames_sent=r["sent"][k],
                last_frame=r["last_frame"], fps=0.0,
                drops={"device": r["device_lost"][k], "host": 0, "detect": 0, "network": 0}, drop_permille={},
                detect_ms=0.0, detect_ms_p99=0.0, blob_count=0.0, queue_depths={}, host=host,
                pid=self._proc.pid or 0, backend="file", error=r["error"])
        return out


def _feeder_main(session: SessionReader | str, camera_ids: tuple[str, ...], endpoint_pipe: Any, window: int,
                 done: Any, stop: Any, result_path: str) -> None:
    """The feeder process: parse, wait for the tracker's endpoint, send every frame; writes its result."""
    set_parent_death_signal(signal.SIGKILL)  # a replay killed by SIGKILL leaves no feeder behind
    sent = [0] * len(camera_ids)
    result: dict[str, Any] = {"sent": sent, "device_lost": [0] * len(camera_ids), "last_frame": -1, "error": ""}
    code = FEEDER_EXIT_ERROR
    ctx = zmq.Context()
    try:
        reader = session if isinstance(session, SessionReader) else SessionReader(session)
        lost, frames, chunks = plan_chunks(reader, camera_ids)
        result.update(device_lost=list(lost), last_frame=int(frames[-1]) if frames.size else -1)
        first = next(chunks, None)  # parsed before the tracker's endpoint is known
        endpoint = endpoint_pipe.recv()
        if endpoint:
            push = ctx.socket(zmq.PUSH)
            push.setsockopt(zmq.LINGER, 30_000)  # deliver every set before the process ends
            push.setsockopt(zmq.SNDHWM, 0)  # the window bounds what is queued; never drop
            push.connect(endpoint)
            try:
                j = 0
                for p in chain([] if first is None else [first], chunks):  # the next chunk parsed as needed
                    if stop.is_set():
                        break
                    j = _send_all(p, push, window, done, stop, sent, j)
            finally:
                push.close()
            code = FEEDER_EXIT_OK
    except CagecapError as exc:
        result["error"] = str(exc)
    finally:
        Path(result_path).write_text(json.dumps(result))
        ctx.term()
    sys.exit(code)


def _send_all(p: FeederPlan, push: zmq.Socket, window: int, done: Any, stop: Any, sent: list[int], j: int) -> int:
    """Every frame of the plan as a BlobSet, at most ``window`` ahead of ``done.value`` (``j`` frames
    were sent before); returns the frames sent in all."""
    ids, ts, expo, flags, blobs, offs = p.camera_ids, p.timestamps_ns, p.exposure_us, p.flags, p.blobs, p.offsets
    u8 = [b.view(np.uint8) for b in blobs]
    isz = BLOB_DTYPE.itemsize
    for f, ks, rs in zip(p.frames.tolist(), p.cams, p.rows):
        if j - done.value >= window:  # full: wait until half the window is free (a poll every 2 ms)
            while j - done.value > window // 2:
                if stop.is_set():
                    return j
                time.sleep(0.002)
        n = [offs[k][i + 1] - offs[k][i] for k, i in zip(ks, rs)]
        data = (u8[ks[0]][offs[ks[0]][rs[0]] * isz: offs[ks[0]][rs[0] + 1] * isz] if len(ks) == 1 else
                np.concatenate([u8[k][offs[k][i] * isz: offs[k][i + 1] * isz] for k, i in zip(ks, rs)]))
        now = time.time_ns()
        msg = wire.BlobSet(camera_ids=tuple(ids[k] for k in ks), frames=(f,) * len(ks), triggers=(-1,) * len(ks),
                           device_timestamps_ns=tuple(ts[k][i] for k, i in zip(ks, rs)),
                           host_timestamps_ns=(now,) * len(ks),
                           exposure_us=tuple(expo[k][i] for k, i in zip(ks, rs)), detect_us=(0.0,) * len(ks),
                           flags=tuple(flags[k][i] for k, i in zip(ks, rs)), counts=tuple(n),
                           blobs=data.view(BLOB_DTYPE), sent_ns=now)
        push.send_multipart(wire.encode(msg), copy=False)
        j += 1
        for k in ks:
            sent[k] += 1
    return j
