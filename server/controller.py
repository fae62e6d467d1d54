"""The server's core: one rig, its supervised pipeline, the session lifecycle, camera health.

The HTTP layer (app.py) is a thin shell over :class:`Controller`; everything here is plain
Python so that it is testable without HTTP and owns every resource through ``close()``.
Not here: HTTP (app.py), drawing the preview JPEG and the scene and rig JSON (views.py), building
the processes' command lines (pipeline.py) and keeping them alive (supervisor.py).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zmq
from cagecap.core import wire
from cagecap.core.curve import load_keys, rig_keys_dir
from cagecap.core.errors import AcquisitionError, CagecapError, ConfigError, SessionError
from cagecap.core.lifecycle import Closing
from cagecap.core.rig import Rig, load_rig
from cagecap.server import recordings
from cagecap.server.aggregate import Aggregator
from cagecap.server.control import ControlClient
from cagecap.server.jobs import Job, JobRunner
from cagecap.server.pipeline import Pipeline, PipelineEndpoints
from cagecap.server.schemas import ReplayRequest, StartSession
from cagecap.server.state import SessionInfo, SessionMachine, SessionState, TransitionError
from cagecap.server.supervisor import Supervisor
from cagecap.server.takes import TakeWatch, disk_status, write_capture_report
from cagecap.server.views import draw_blobs, rig_summary, scene_to_json, session_dict

TRACKER_POLL_S = 0.5
FINAL_HEARTBEAT_S = 0.3


class UnknownCamera(CagecapError):
    """A camera id neither in the rig nor reporting (HTTP 404)."""


@dataclass(frozen=True)
class ServerConfig:
    """How `cagecap serve` runs: the rig, the folders, the HTTP bind, what to launch, timeouts and the model."""

    rig: str                                   # path or bundled rig name
    sessions_dir: Path = Path("sessions")
    run_dir: Path = Path(".cagecap")           # process logs, replay outputs
    host: str = "127.0.0.1"
    port: int = 8000
    launch: bool = True                        # start local workers and the tracker
    remote_cameras: tuple[str, ...] = ()       # cameras whose workers run elsewhere and connect in
    endpoints: PipelineEndpoints | None = None  # None: from the rig's network section / defaults
    extra_worker_args: tuple[str, ...] = ()
    extra_tracker_args: tuple[str, ...] = ()
    live_hz: float = 30.0
    worker_start_timeout_s: float = 30.0
    model: str | None = None                   # actor.yaml: model-aided tracking, labels, skeleton (tracker, replays)
    keys: str | None = None                    # CURVE key folder (default: the rig's network.keys)


class Controller(Closing):
    """One rig's server, everything the HTTP layer asks for.

    It owns the aggregator (heartbeats and 3D frames), the supervisor (child processes), the replay jobs, the
    control client and the session state machine. ``start()`` launches the pipeline; ``close()`` (or leaving a
    ``with`` block) stops a running session, the jobs, the processes and the sockets. Methods are called from
    HTTP threads: readers take snapshots, lifecycle requests go through the :class:`SessionMachine` and raise
    TransitionError when not allowed.
    """

    def __init__(self, config: ServerConfig, context: zmq.Context | None = None):
        self.config = config
        self.rig: Rig = load_rig(config.rig)
        if config.model and not Path(config.model).is_file():
            raise ConfigError(f"--model {config.model}: no such file (build one with cagecap model build)")
        self.started_mono = time.monotonic()
        self.started_ns = time.time_ns()
        self.sessions_dir = Path(config.sessions_dir).resolve()
        self.sessions_dir.mkdir(parents=True, exist_ok=True)
        self.run_dir = Path(config.run_dir).resolve()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.ws_clients = 0
        self.machine = SessionMachine()
        self._ctx = context or zmq.Context()
        remote = set(config.remote_cameras) | _remote_by_host(self.rig)
        unknown = sorted(remote - set(self.rig.camera_ids))
        if unknown:
            raise ConfigError(f"--remote: no camera {', '.join(unknown)} in rig {self.rig.name!r}")
        self.remote_cameras = tuple(c for c in self.rig.camera_ids if c in remote)
        self.local_cameras = tuple(c for c in self.rig.camera_ids if c not in remote)
        self.endpoints = config.endpoints or PipelineEndpoints.from_rig(self.rig, config.host)
        keys_dir = rig_keys_dir(self.rig.network, self.rig.source_path, config.keys)
        self.keys = load_keys(keys_dir)
        self.aggregator = Aggregator(self.rig.camera_ids, self.endpoints.stats_bind, self.endpoints.frames_connect,
                                     remote=self.remote_cameras, context=self._ctx,
                                     on_new_worker=self._on_new_worker, keys=self.keys,
                                     hosts={c.id: c.host for c in self.rig.cameras if c.host})
        self.supervisor = Supervisor(self.run_dir / "logs")
        self.jobs = JobRunner(self.run_dir / "replays")
        self.control = ControlClient(self._ctx, keys=self.keys, key_for=self.aggregator.control_key)
        self.pipeline = Pipeline(self.rig, self.endpoints, self.local_cameras, self.supervisor,
                                 worker_args=config.extra_worker_args, tracker_args=config.extra_tracker_args,
                                 keys=keys_dir,
                                 model=str(Path(config.model).resolve()) if config.model else None)
        self._detector_overrides: dict[str, dict[str, Any]] = {}
        self._rig_info = rig_summary(self.rig)
        self._late_at_start: dict[str, int] = {}
        self.take_watch = TakeWatch()
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll_tracker, name="cagecap-tracker-poll", daemon=True)

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        """Launch the local workers and the tracker (unless ``launch`` is off); start polling the tracker."""
        if self.config.launch:
            self.pipeline.launch(record_to=None)
        self._poller.start()

    def _poll_tracker(self) -> None:
        """Ask the tracker host for its per-camera counters (late packets) twice a second."""
        while not self._stop.wait(TRACKER_POLL_S):
            self._watch_take()
            if not self.config.launch or self.supervisor.pid("tracker") is None:
                continue
            try:
                reply = self.control.request(self.endpoints.tracker_status, wire.Control("status"), timeout_ms=1000)
            except (AcquisitionError, zmq.ZMQError):
                continue  # starting or restarting; the process table shows it
            if isinstance(reply, wire.ControlReply) and reply.ok:
                self.aggregator.tracker_status(dict(reply.data))

    def _watch_take(self) -> None:
        """While recording: a worker that stopped recording (disk full) makes the session incomplete, with
        the worker's reason; it streams on and is not restarted into the same failure."""
        if self.machine.state is not SessionState.RECORDING:
            return
        for cam in self.local_cameras:
            s = self.aggregator.latest(cam)[0]
            reason = self.take_watch.observe(cam, s.recording_error) if s is not None else None
            if reason:
                self.machine.problem(reason)

    def close(self) -> None:
        """Stop a running session (closing its recording), the jobs, the child processes and the sockets."""
        self._stop.set()  # also tells _relaunch not to start workers again: the supervisor stops them all
        if self._poller.is_alive():
            self._poller.join(timeout=3)
        try:
            if self.machine.state in (SessionState.LIVE, SessionState.RECORDING):
                self.stop_session()
        except (TransitionError, SessionError, AcquisitionError):
            pass
        self.jobs.close()
        self.supervisor.close()
        self.aggregator.close()
        self._ctx.term()

    # -- reading --------------------------------------------------------------------------------
    def status(self) -> dict:
        """GET /api/status: state and reason, rig, current and last session, uptime, processes and their events,
        local and remote cameras, endpoints, message counters, notes.
        """
        m = self.machine
        sess = m.session
        return {
            "state": m.state.value, "reason": m.reason,
            "rig": self._rig_info,
            "session": session_dict(sess), "last_session": session_dict(m.last_session),
            "uptime_s": round(time.monotonic() - self.started_mono, 3), "started_ns": self.started_ns,
            "processes": self.process_status(), "process_events": self.supervisor.events()[-50:],
            "local_cameras": list(self.local_cameras), "remote_cameras": list(self.remote_cameras),
            "endpoints": self.endpoints.public(), "messages": self.aggregator.counters(),
            "sessions_dir": str(self.sessions_dir), "notes": list(self.pipeline.notes),
            "disk": disk_status(self.sessions_dir), "recording_problems": self.take_watch.snapshot(),
        }

    def process_status(self) -> list[dict]:
        """The supervised processes: name, pid, state, restarts, uptime, last exit code, log."""
        return self.supervisor.status()

    def cameras(self) -> list[dict]:
        """GET /api/cameras: the aggregator's rows plus each rig camera's resolution and detector settings (live
        changes applied).
        """
        rows = self.aggregator.camera_rows()
        for r in rows:
            if r["id"] in self.rig.camera_ids:
                cfg = self.rig.camera(r["id"])
                r["resolution"] = list(cfg.resolution)
                r["detector"] = {**dict(cfg.detector), **self._detector_overrides.get(r["id"], {})}
        return rows

    def scene_json(self) -> dict | None:
        """The latest 3D frame as the dashboard's JSON (:func:`views.scene_to_json`); None before the first."""
        msg, desc, age, pose = self.aggregator.scene()
        if msg is None:
            return None
        return scene_to_json(msg, desc, age, pose, self.aggregator.rigid_bodies())

    def sessions(self) -> list[dict]:
        """GET /api/sessions: the recordings, newest first; ``in_progress`` marks the one being recorded."""
        current = self.machine.session
        rows = recordings.list_sessions(self.sessions_dir)
        for r in rows:
            r["in_progress"] = bool(current is not None and current.record and current.path == r["path"])
        return rows

    # -- session lifecycle -----------------------------------------------------------------------
    def start_session(self, req: StartSession) -> dict:
        """Start session ``req.name``; returns the status.

        With ``record``, the local workers restart recording into the sessions folder and this returns once
        every camera runs again. TransitionError: a session runs, the name is taken, or nothing local can
        record; AcquisitionError: a camera did not start (the machine is then in ERROR and the workers run live
        again).
        """
        path = recordings.session_path(self.sessions_dir, req.name)
        if req.record and (not self.config.launch or not self.local_cameras):
            raise TransitionError("this server runs no local workers (--no-launch or only remote cameras), so it "
                                  "cannot record; record on the camera hosts (cagecap worker --record)")
        if req.record and path.exists() and any(path.iterdir()):
            raise TransitionError(f"a recording named {req.name!r} exists already; choose another name")
        info = SessionInfo(req.name, req.record, time.time_ns(), str(path) if req.record else None)
        self.machine.begin_start(info)
        try:
            if req.record:
                recordings.prepare_session(path, self.rig, self.local_cameras, self._detector_overrides)
                self.take_watch.reset()
                self._relaunch(record_to=path)
        except Exception as exc:  # noqa: BLE001 -- any failure must leave the machine in ERROR, then re-raise
            self.machine.fail(f"start of {req.name!r} failed: {exc}")
            if req.record:  # do not leave workers recording a session that is not running
                try:
                    self._relaunch(record_to=None)
                except (CagecapError, OSError):
                    pass  # the process table and the logs tell the rest
            raise
        self.machine.finish_start()
        return self.status()

    def stop_session(self) -> dict:
        """Stop the running session; a recording's workers restart live and the answer's ``recording`` summarises
        the take.
        """
        info = self.machine.begin_stop()
        try:
            if info.record:
                self._relaunch(record_to=None)
        except Exception as exc:  # noqa: BLE001
            self.machine.fail(f"stop of {info.name!r} failed: {exc}")
            raise
        self.machine.finish_stop(time.time_ns())
        out = self.status()
        if info.record and info.path:
            out["recording"] = recordings.summarise(Path(info.path))
        return out

    def _relaunch(self, record_to: Path | None) -> None:
        """Restart the local workers to start or end a recording.  Starting waits until every camera
        runs again (the state says "recording" only when it is true); ending returns once the old
        workers have exited, i.e. the recording is closed, while the live workers come back."""
        if not self.config.launch:
            return
        if self._stop.is_set():  # shutting down: stopping the workers closes their recordings
            old = self.aggregator.pids()
            codes = self.pipeline.stop_workers()
            if record_to is None and self.machine.session is not None and self.machine.session.path:
                self._write_capture_report(Path(self.machine.session.path), old, codes)
            return
        old = self.aggregator.pids()
        codes = self.pipeline.stop_workers()
        recording = self.machine.session.path if self.machine.session and self.machine.session.record else None
        if record_to is None and recording:
            self._write_capture_report(Path(recording), old, codes)
        self.pipeline.start_workers(record_to)
        if record_to is None:
            return
        self._late_at_start = {c: self.aggregator.latest(c)[1] for c in self.local_cameras}
        late = self.aggregator.wait_running(self.local_cameras, old, self.config.worker_start_timeout_s)
        if late:
            raise AcquisitionError(f"camera(s) {', '.join(late)} did not start within "
                                   f"{self.config.worker_start_timeout_s:g} s; see {self.run_dir / 'logs'}")

    def _write_capture_report(self, path: Path, pids: dict[str, int], codes: dict[str, int | None]) -> None:
        """SESSION/capture.json (as ``cagecap record`` writes it): per camera the recording workers'
        frames and drops by cause, from their last heartbeat (sent on exit), and the tracker's late
        packets during the take."""
        time.sleep(FINAL_HEARTBEAT_S)  # the exiting workers' last heartbeats are in flight
        self._watch_take_final()
        workers: dict[str, Any] = {}
        for cam in self.local_cameras:
            s, late, _ = self.aggregator.latest(cam)
            mine = s is not None and s.pid == pids.get(cam)
            drops = {k: int(s.drops.get(k, 0)) for k in wire.DROP_CAUSES} if mine and s is not None else {}
            if mine:
                drops["late"] = max(0, late - self._late_at_start.get(cam, late))
            workers[cam] = {"frames": int(s.frames) if mine and s is not None else None, "stream_drops": drops,
                            "exit_code": codes.get(cam), "error": (s.error if mine and s is not None else
                                                                   "no final heartbeat from the recording worker")}
        # the take ran until the last frame a recording worker handled (a camera whose disk filled streamed on)
        last = max((s.last_frame for c in self.local_cameras if (s := self.aggregator.latest(c)[0]) is not None
                    and s.pid == pids.get(c)), default=None)
        try:
            write_capture_report(path, self.rig.sync.mode, list(self.local_cameras), workers,
                                 self.take_watch.snapshot(), "cagecap serve", last=last)
        except (OSError, CagecapError) as exc:  # the recording itself stays readable
            self.pipeline.notes.append(f"cannot write {path / 'capture.json'}: {exc}")

    def _watch_take_final(self) -> None:
        """The recording workers' last heartbeats (sent on exit) may carry a recording error not yet seen."""
        for cam in self.local_cameras:
            s = self.aggregator.latest(cam)[0]
            if s is not None:
                self.take_watch.observe(cam, s.recording_error)

    def _on_new_worker(self, cam_id: str, endpoint: str) -> None:
        """A worker (re)started, e.g. for a recording: give it the detector changes made live."""
        changes = self._detector_overrides.get(cam_id)
        if not changes:
            return

        def send() -> None:
            """Reapply the changes; a worker that does not answer gets them at its next restart."""
            try:
                self.control.request(endpoint, wire.Control("set_detector", camera_id=cam_id, params=changes))
            except (AcquisitionError, zmq.ZMQError):
                pass  # the tile shows the worker's state; the next restart tries again

        threading.Thread(target=send, name=f"reapply-{cam_id}", daemon=True).start()

    # -- cameras -------------------------------------------------------------------------------
    def _endpoint(self, cam_id: str) -> str:
        if cam_id not in self.rig.camera_ids and cam_id not in {r["id"] for r in self.aggregator.camera_rows()}:
            raise UnknownCamera(f"no camera {cam_id!r} (the rig has {', '.join(self.rig.camera_ids)})")
        ep = self.aggregator.control_endpoint(cam_id)
        if ep is None:
            raise AcquisitionError(f"camera {cam_id!r} has not reported yet (no heartbeat from its worker); "
                                   "is the worker running?")
        return ep

    def set_detector(self, cam_id: str, changes: dict[str, Any]) -> dict:
        """Validate ``changes`` (ConfigError), send them to the camera's worker and keep them for its restarts and
        the next recording's rig.yaml; returns the camera's detector settings now.
        """
        from cagecap.core import validation as v
        from cagecap.detect.config import validate_detector

        p = v.Problems()
        validate_detector(p, changes, "detector")
        if p.items:
            raise ConfigError(p.items)
        ep = self._endpoint(cam_id)
        reply = self.control.request(ep, wire.Control("set_detector", camera_id=cam_id, params=changes))
        if not isinstance(reply, wire.ControlReply) or not reply.ok:
            raise ConfigError(f"camera {cam_id}: the worker refused the detector settings: "
                              f"{getattr(reply, 'message', type(reply).__name__)}")
        self._detector_overrides.setdefault(cam_id, {}).update(changes)
        base = dict(self.rig.camera(cam_id).detector) if cam_id in self.rig.camera_ids else {}
        return {"camera": cam_id, "detector": {**base, **self._detector_overrides[cam_id]},
                "worker": reply.message}

    def preview(self, cam_id: str, max_width: int = 640, quality: int = 80) -> tuple[bytes, dict]:
        """The camera's latest frame as JPEG (at most ``max_width`` px wide) with its blobs drawn, and {frame,
        blobs}; AcquisitionError unless its worker runs.
        """
        ep = self._endpoint(cam_id)
        state = self.aggregator.state(cam_id)
        if state != "running":  # a starting or stopping worker answers late or never: do not tie up a thread
            raise AcquisitionError(f"camera {cam_id!r} is {state}; no preview until it runs")
        reply = self.control.request(ep, wire.Control("preview", camera_id=cam_id,
                                                      params={"max_width": max_width, "quality": quality}))
        if not isinstance(reply, wire.PreviewReply):
            raise AcquisitionError(f"camera {cam_id}: no preview ({getattr(reply, 'message', '')})")
        cfg = self.rig.camera(cam_id) if cam_id in self.rig.camera_ids else None
        sensor_w = cfg.resolution[0] if cfg else reply.width
        return draw_blobs(reply.jpeg, reply.blobs, reply.width / sensor_w, quality), {
            "frame": reply.frame, "blobs": int(reply.blobs.size)}

    # -- replay ----------------------------------------------------------------------------------
    def replay(self, req: ReplayRequest) -> Job:
        """Queue a replay of recording ``req.session`` (not while it is being recorded); returns the job."""
        path = recordings.session_path(self.sessions_dir, req.session)
        current = self.machine.session
        if current is not None and current.record and current.path == str(path):
            raise TransitionError(f"{req.session!r} is being recorded; stop the session before replaying it")
        if not (path / "session.json").is_file():
            raise SessionError(f"no recording named {req.session!r} under {self.sessions_dir}")
        return self.jobs.submit_replay(path, blobs=req.blobs, model=self.pipeline.model)

    def job(self, jid: str) -> Job:
        """The job with id ``jid`` (JobNotFound if none)."""
        return self.jobs.get(jid)


def _remote_by_host(rig: Rig) -> set[str]:
    import socket

    local = {None, "", "localhost", "127.0.0.1", "::1", socket.gethostname(), socket.getfqdn()}
    return {c.id for c in rig.cameras if c.host not in local}
