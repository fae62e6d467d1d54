"""Background jobs (replays of recorded sessions) run as child processes, with status by id.

A replay is ``cagecap replay SESSION --out OUT`` in a subprocess, so the server's event loop and
the live pipeline are not slowed by it.  Its outputs (docs/architecture.md: markers.c3d, markers.csv,
report.json, maybe skeleton.bvh) are listed when it ends and served under /api/jobs/{id}/files.

Not here: the replay itself (``cagecap replay``, track/replay.py) or the live pipeline
(pipeline.py).
"""

from __future__ import annotations

import json
import re
import subprocess
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from cagecap.core.errors import CagecapError
from cagecap.core.lifecycle import Closing
from cagecap.server.supervisor import cagecap_argv

_PROGRESS_RE = re.compile(r"(\d+)/(\d+)")
MAX_JOBS = 100


class JobNotFound(CagecapError):
    """No job with that id (HTTP 404)."""

    pass


@dataclass
class Job:
    """One replay: its argv, output folder and log, and its state (queued, running, done or failed)."""

    id: str
    kind: str
    session: str
    out: Path
    argv: tuple[str, ...]
    state: str = "queued"  # queued | running | done | failed
    created_ns: int = field(default_factory=time.time_ns)
    finished_ns: int | None = None
    returncode: int | None = None
    error: str | None = None
    popen: subprocess.Popen | None = None

    @property
    def log(self) -> Path:
        """The job's log (the child's stdout and stderr), beside its output folder."""
        return self.out.parent / f"{self.out.name}.log"

    def progress(self) -> float | None:
        """0..1 from the last "i/n" of the job's progress bar, if it printed one."""
        if self.state == "done":
            return 1.0
        try:
            text = self.log.read_bytes()[-400:].decode("utf-8", "replace")
        except OSError:
            return None
        hits = _PROGRESS_RE.findall(text)
        if not hits:
            return None
        i, n = (int(x) for x in hits[-1])
        return min(1.0, i / n) if n else None

    def files(self) -> list[dict]:
        """The output files so far: name, size in bytes and download URL."""
        if not self.out.is_dir():
            return []
        return [{"name": p.name, "bytes": p.stat().st_size, "url": f"/api/jobs/{self.id}/files/{p.name}"}
                for p in sorted(self.out.iterdir()) if p.is_file()]

    def to_dict(self) -> dict:
        """The job as GET /api/jobs/{id} shows it; a finished job carries its report.json."""
        d = {"id": self.id, "kind": self.kind, "session": self.session, "state": self.state,
             "created_ns": self.created_ns, "finished_ns": self.finished_ns, "returncode": self.returncode,
             "error": self.error, "progress": self.progress(), "out": str(self.out), "files": self.files()}
        report = self.out / "report.json"
        if self.state == "done" and report.is_file():
            try:
                d["report"] = json.loads(report.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                d["report_error"] = str(exc)
        return d


class JobRunner(Closing):
    """Runs each replay job in its own thread and child process; ``submit_replay`` returns at once."""

    def __init__(self, out_root: Path, timeout_s: float = 3600.0):
        self.out_root = Path(out_root)
        self.timeout_s = timeout_s
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()
        self._closed = False

    def submit_replay(self, session_dir: Path, *, blobs: bool = False, model: str | None = None) -> Job:
        """Start ``cagecap replay`` of ``session_dir`` in the background and return its job at once.

        ``blobs``: reuse the recorded blobs instead of detecting again; ``model``: an actor model. Beyond
        MAX_JOBS the oldest finished jobs are forgotten.
        """
        jid = uuid.uuid4().hex[:12]
        out = self.out_root / f"{session_dir.name}-{jid}"
        argv = cagecap_argv("replay", str(session_dir), "--out", str(out), *(("--blobs",) if blobs else ()),
                            *(("--model", model) if model else ()))
        job = Job(jid, "replay", session_dir.name, out, argv)
        with self._lock:
            if self._closed:
                raise CagecapError("the server is shutting down")
            self._jobs[jid] = job
            while len(self._jobs) > MAX_JOBS:  # forget the oldest finished job
                old = next((k for k, j in self._jobs.items() if j.state in ("done", "failed")), None)
                if old is None:
                    break
                del self._jobs[old]
        threading.Thread(target=self._run, args=(job,), name=f"job-{jid}", daemon=True).start()
        return job

    def get(self, jid: str) -> Job:
        """The job ``jid`` (JobNotFound if none)."""
        with self._lock:
            job = self._jobs.get(jid)
        if job is None:
            raise JobNotFound(f"no job {jid!r}")
        return job

    def list(self) -> list[Job]:
        """Every remembered job, oldest first."""
        with self._lock:
            return list(self._jobs.values())

    def _run(self, job: Job) -> None:
        self.out_root.mkdir(parents=True, exist_ok=True)
        job.state = "running"
        try:
            with open(job.log, "wb") as log:
                job.popen = subprocess.Popen(job.argv, stdin=subprocess.DEVNULL, stdout=log,
                                             stderr=subprocess.STDOUT)
                try:
                    job.returncode = job.popen.wait(timeout=self.timeout_s)
                except subprocess.TimeoutExpired:
                    job.popen.kill()
                    job.returncode = job.popen.wait()
                    job.error = f"timed out after {self.timeout_s:.0f} s"
        except OSError as exc:
            job.error = f"cannot start: {exc}"
        job.finished_ns = time.time_ns()
        if job.returncode == 0 and job.error is None:
            job.state = "done"
        else:
            job.state = "failed"
            if job.error is None:
                tail = job.log.read_bytes()[-1500:].decode("utf-8", "replace") if job.log.is_file() else ""
                job.error = f"exit code {job.returncode}: {tail.strip()}"

    def close(self) -> None:
        """Refuse new jobs and end the running ones (SIGTERM, then SIGKILL after 5 s)."""
        with self._lock:
            self._closed = True
            jobs = list(self._jobs.values())
        for j in jobs:
            if j.popen is not None and j.popen.poll() is None:
                j.popen.terminate()
                try:
                    j.popen.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    j.popen.kill()
