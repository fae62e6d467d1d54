"""The --blobs replay feeder: every camera of a recorded session from one thread, one BlobSet per frame.

A ``cagecap replay --blobs`` has nothing to decode or detect, so eight capture workers (threads
reading, queueing, accounting, encoding and sending a packet each per frame, all under the
replaying process's one GIL) cost more than the tracker itself.  :class:`BlobFeeder` reads each
camera's frames.csv + blobs.csv once, and for every recorded frame number (in order) sends one
:class:`~cagecap.core.wire.BlobSet` holding the packets of exactly the cameras that recorded it,
through a real ZeroMQ PUSH socket into the tracker's PULL: the wire, the decoder and the frame
assembly are the live ones.  Each camera's packet is what its file-backend worker would have sent
(the recorded frame number and ``timestamp_ns`` as the device clock, ``exposure_us``,
``FLAG_REPLAY``, ``FLAG_GAP_BEFORE`` after frames missing from its frames.csv), so the tracker's
outputs are the same byte for byte.

Flow control: at most ``window`` frames are in flight (sent and not yet handled by the tracker;
:meth:`BlobFeeder.consumed` is called per handled frame), so a long take is never all in memory
and nothing is ever dropped.  Per camera it keeps what a worker's heartbeat would say
(:meth:`BlobFeeder.stats`: frames, frames sent, device drops = the recorded gaps).

Not here: the tracker (track.service), the replay around it (track.replay).
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import zmq
from cagecap.core import wire
from cagecap.core.blobs import BLOB_DTYPE
from cagecap.core.errors import CagecapError, SessionError
from cagecap.core.session import SessionReader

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
    device_lost: tuple[int, ...]


def plan(reader: SessionReader, camera_ids: Sequence[str]) -> FeederPlan:
    """The session's cameras -> the frames to send (blobs.csv parsed once per camera)."""
    ts, expo, flags, blobs, offs, lost, index = [], [], [], [], [], [], []
    for cam in camera_ids:
        take = reader.camera(cam)
        fr = take.frames
        rows_fr, rows_all = take.blob_rows()  # ascending frame numbers; rows of frames not in frames.csv unused
        lo, hi = np.searchsorted(rows_fr, fr, "left"), np.searchsorted(rows_fr, fr, "right")
        if fr.size and not (np.all(np.diff(fr) > 0) and np.all(lo[1:] >= hi[:-1])):
            raise SessionError(f"{take.folder / 'frames.csv'}: frame numbers are not increasing")
        keep = np.concatenate([np.arange(a, b) for a, b in zip(lo.tolist(), hi.tolist())]) if fr.size else lo
        blobs.append(np.ascontiguousarray(rows_all[keep.astype(np.int64)]))
        offs.append(np.concatenate([[0], np.cumsum(hi - lo)]).tolist())
        gap = np.zeros(fr.size, np.int64)
        gap[1:] = np.maximum(0, np.diff(fr) - 1)  # frames missing before a row: the worker's lost_before
        flags.append(np.where(gap > 0, wire.FLAG_REPLAY | wire.FLAG_GAP_BEFORE, wire.FLAG_REPLAY).tolist())
        lost.append(int(gap.sum()))
        ts.append(take.timestamps_ns.tolist())
        ex = take.columns.get("exposure_us")
        expo.append([math.nan] * fr.size if ex is None else np.asarray(ex, np.float64).tolist())
        index.append({int(f): i for i, f in enumerate(fr.tolist())})
    frames = np.array(sorted(set().union(*index)) if index else [], np.int64)
    cams = tuple(tuple(k for k in range(len(index)) if f in index[k]) for f in frames.tolist())
    rows = tuple(tuple(index[k][f] for k in ks) for f, ks in zip(frames.tolist(), cams))
    return FeederPlan(tuple(camera_ids), frames, cams, rows, tuple(ts), tuple(expo), tuple(flags), tuple(blobs),
                      tuple(offs), tuple(lost))


class BlobFeeder:
    """One thread sending a session's frames as BlobSets to ``endpoint``; the interface of a replay
    worker that replay uses (``start``, ``is_alive``, ``join``, ``terminate``, ``exitcode``).

    ``consumed()`` must be called once per frame the tracker handled (it opens the window).
    """

    def __init__(self, reader: SessionReader, camera_ids: Sequence[str], ctx: zmq.Context, endpoint: str,
                 window: int = 256):
        self.reader = reader
        self.camera_ids = tuple(camera_ids)
        self.exitcode: int | None = None
        self.error = ""
        self.sent = [0] * len(self.camera_ids)
        self.plan: FeederPlan | None = None
        self._ctx, self._endpoint = ctx, endpoint
        self.window = max(2, window)
        self._done = 0  # frames the tracker handled (written by its thread only)
        self._frames_sent = 0
        self._room = threading.Event()  # set by the tracker when half the window is free again
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name="replay-feeder", daemon=True)

    def consumed(self) -> None:
        """One frame handled.  The feeder is woken once per half window, not per frame: waking a
        thread costs the tracker's thread a GIL hand-over each time."""
        self._done += 1
        if self._frames_sent - self._done <= self.window // 2 and not self._room.is_set():
            self._room.set()

    def _wait_for_room(self) -> bool:
        """Block while ``window`` frames are in flight; False when told to stop."""
        while self._frames_sent - self._done >= self.window:
            self._room.clear()
            if self._frames_sent - self._done < self.window:  # handled meanwhile
                break
            self._room.wait(0.2)
            if self._stop.is_set():
                return False
        return not self._stop.is_set()

    def start(self) -> None:
        self._thread.start()

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def terminate(self) -> None:
        self._stop.set()

    def _main(self) -> None:
        self.exitcode = FEEDER_EXIT_ERROR  # until it returns
        push = self._ctx.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 30_000)  # deliver every set before the socket goes
        push.setsockopt(zmq.SNDHWM, 0)  # the window bounds what is queued; never drop
        try:
            push.connect(self._endpoint)
            self.plan = plan(self.reader, self.camera_ids)
            self._send_all(push)
            self.exitcode = FEEDER_EXIT_OK
        except CagecapError as exc:
            self.error = str(exc)
        finally:
            push.close()

    def _send_all(self, push: zmq.Socket) -> None:
        p = self.plan
        assert p is not None
        ids, ts, expo, flags, blobs, offs = p.camera_ids, p.timestamps_ns, p.exposure_us, p.flags, p.blobs, p.offsets
        u8 = [b.view(np.uint8) for b in blobs]
        isz = BLOB_DTYPE.itemsize
        for f, ks, rs in zip(p.frames.tolist(), p.cams, p.rows):
            if not self._wait_for_room():
                return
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
            self._frames_sent += 1
            for k in ks:
                self.sent[k] += 1

    def stats(self) -> dict[str, wire.WorkerStats]:
        """Per camera what its worker's last heartbeat would say (the replay report's ``worker`` and
        device drops)."""
        p = self.plan
        host, pid, now = socket.gethostname(), os.getpid(), time.time_ns()
        out = {}
        for k, cam in enumerate(self.camera_ids):
            lost = p.device_lost[k] if p is not None else 0
            state = wire.WorkerState.ERROR if self.error else wire.WorkerState.STOPPED
            out[cam] = wire.WorkerStats(
                camera_id=cam, seq=1, time_ns=now, state=state.value, frames=self.sent[k], frames_sent=self.sent[k],
                last_frame=int(p.frames[-1]) if p is not None and p.frames.size else -1, fps=0.0,
                drops={"device": lost, "host": 0, "detect": 0, "network": 0}, drop_permille={}, detect_ms=0.0,
                detect_ms_p99=0.0, blob_count=0.0, queue_depths={}, host=host, pid=pid, backend="file",
                error=self.error)
        return out
