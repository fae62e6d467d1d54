"""A recorded take's integrity on the server: free space, recording problems, SESSION/capture.json.

- :func:`disk_status`: free space of the sessions folder, with a warning below ``WARN_FREE_BYTES``
  or ``WARN_FREE_FRACTION`` (GET /api/status ``disk``, /metrics ``cagecap_sessions_free_bytes``).
- :class:`TakeWatch`: while a session records, the workers' heartbeats say when one stopped
  recording (``recording_error``, e.g. ``disk full on <path> at frame N``); the session then
  carries that reason and is listed incomplete -- the worker is not restarted into the same failure.
- capture.json (core.recovery): reserved at the start of a take, written at its end.
"""

from __future__ import annotations

import shutil
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cagecap.core.recovery import read_capture_report, reserve_capture_report, write_capture_report

__all__ = ["TakeWatch", "disk_status", "read_capture_report", "reserve_capture_report", "write_capture_report"]

WARN_FREE_BYTES = 2 * 1024**3   # below this the dashboard warns (a 12-camera take writes ~1 GB a minute)
WARN_FREE_FRACTION = 0.05


def disk_status(path: Path, warn_free_bytes: int = WARN_FREE_BYTES,
                warn_fraction: float = WARN_FREE_FRACTION) -> dict[str, Any]:
    """Free and total bytes of the filesystem holding ``path``, and a warning when space runs low."""
    try:
        usage = shutil.disk_usage(path)
    except OSError as exc:
        return {"path": str(path), "free_bytes": None, "total_bytes": None, "warning": f"cannot stat: {exc}"}
    low = usage.free < warn_free_bytes or usage.free < warn_fraction * usage.total
    warning = (f"only {usage.free / 1024**2:.0f} MB free of {usage.total / 1024**2:.0f} MB on {path}"
               if low else None)
    return {"path": str(path), "free_bytes": int(usage.free), "total_bytes": int(usage.total), "warning": warning}


@dataclass
class TakeWatch:
    """Recording problems per camera of the session being recorded (thread-safe)."""

    problems: dict[str, str] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def reset(self) -> None:
        with self._lock:
            self.problems.clear()

    def observe(self, camera: str, recording_error: str) -> str | None:
        """A heartbeat's ``recording_error``; returns the session's reason when this is news."""
        if not recording_error:
            return None
        with self._lock:
            if camera in self.problems:
                return None
            self.problems[camera] = recording_error
        return f"camera {camera}: {recording_error}"

    def snapshot(self) -> dict[str, str]:
        with self._lock:
            return dict(self.problems)
