"""Fault injection on a real recorded session, and the wire fuzz; prints the accounting table and the bars.

Scenario (real processes, real signals, real ZeroMQ, real HTTP): ``cagecap demo`` on a small
synthetic rig records a session while
  1. one camera's worker process is SIGKILLed (the supervisor restarts it; it appends),
  2. another camera's worker is SIGSTOPped for 3 s, then SIGCONTed,
  3. the tracker is SIGKILLed (restarted),
  4. the server itself is SIGKILLed at the end, still recording.
/metrics is sampled every 0.3 s throughout.  Then, as the next server would, every camera folder is
reconciled (core.recovery) and accounted over the take.

Bars: every image on disk listed in its frames.csv; every listed frame readable; per camera
recorded + sum(drops) = triggered with nothing unaccounted; no /metrics counter ever decreased; no
child process alive 2 s after the server's SIGKILL.  Fuzz: N random and mutated messages into the
tracker's PULL socket, valid frames in between (tests/track/test_fuzz.py runs a small one).

Run: python bench/faults.py [--cameras 3] [--fps 30] [--fuzz 10000]
The machine may be shared: timings are not bars here, counts are.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import zmq

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cagecap.core import wire  # noqa: E402
from cagecap.core.blobs import make_blobs  # noqa: E402
from cagecap.core.orphans import alive, descendants  # noqa: E402
from cagecap.core.recovery import account_session, first_column_ints, reconcile_session, stored_frames  # noqa: E402
from cagecap.core.session import SessionReader  # noqa: E402
from cagecap.core.wire_fuzz import Fuzzer, HostileLog, PublishedFrames, send_hostile  # noqa: E402
from cagecap.server.pipeline import free_tcp_ports  # noqa: E402
from cagecap.synth.small_rig import write_small_synthetic_rig  # noqa: E402

COUNTER = re.compile(r'^(cagecap_\w+_total)\{([^}]*)\} ([0-9.e+-]+)$', re.M)


def wait(pred: Any, timeout_s: float, what: str) -> Any:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            v = pred()
        except (httpx.HTTPError, KeyError, ValueError):
            v = None
        if v:
            return v
        time.sleep(0.2)
    raise SystemExit(f"faults: timed out waiting for {what}")


class MetricsWatch:
    """Samples every *_total counter of /metrics; remembers every decrease."""

    def __init__(self) -> None:
        self.last: dict[str, float] = {}
        self.decreases: list[str] = []
        self.samples = 0

    def sample(self, c: httpx.Client) -> None:
        try:
            text = c.get("/metrics", timeout=2).text
        except httpx.HTTPError:
            return
        self.samples += 1
        for name, labels, value in COUNTER.findall(text):
            key, v = f"{name}{{{labels}}}", float(value)
            if key in self.last and v < self.last[key]:
                self.decreases.append(f"{key}: {self.last[key]:g} -> {v:g}")
            self.last[key] = v


def camera_pid(c: httpx.Client, cam: str) -> int:
    row = next(r for r in c.get("/api/cameras").json() if r["id"] == cam)
    return int(row["pid"])


def sleep_sampling(c: httpx.Client, watch: MetricsWatch, seconds: float) -> None:
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        watch.sample(c)
        time.sleep(0.3)


def scenario(n_cams: int, fps: float, tmp: Path) -> dict[str, Any]:
    rig = write_small_synthetic_rig(tmp / "rig.yaml", n_cameras=n_cams, fps=fps)
    sessions = tmp / "sessions"
    log_path = tmp / "serve.log"
    with open(log_path, "wb") as log:
        server = subprocess.Popen([sys.executable, "-m", "cagecap.server.cli", "demo", "--rig", str(rig),
                                   "--fps", f"{fps:g}", "--port", "0", "--sessions", str(sessions),
                                   "--run-dir", str(tmp / "run")], stdout=log, stderr=subprocess.STDOUT,
                                  env={**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}, cwd=tmp)
    url = wait(lambda: (m := re.search(r"dashboard: (http://\S+)/", log_path.read_text())) and m.group(1), 90, "URL")
    cams = [f"cam{i}" for i in range(n_cams)]
    watch = MetricsWatch()
    events: list[str] = []
    with httpx.Client(base_url=url, timeout=30) as c:
        wait(lambda: all(r["state"] == "running" for r in c.get("/api/cameras").json()), 90, "cameras running")
        r = c.post("/api/session/start", json={"name": "take", "record": True})
        if r.status_code != 200:
            raise SystemExit(f"faults: cannot start recording: {r.text}")
        sleep_sampling(c, watch, 3.0)
        pid = camera_pid(c, cams[0])
        os.kill(pid, signal.SIGKILL)
        events.append(f"SIGKILL worker {cams[0]} (pid {pid})")
        sleep_sampling(c, watch, 2.0)
        pid1 = camera_pid(c, cams[1])
        os.kill(pid1, signal.SIGSTOP)
        events.append(f"SIGSTOP worker {cams[1]} (pid {pid1}) for 3 s")
        sleep_sampling(c, watch, 3.0)
        os.kill(pid1, signal.SIGCONT)
        tracker = next(p["pid"] for p in c.get("/api/status").json()["processes"] if p["name"] == "tracker")
        os.kill(tracker, signal.SIGKILL)
        events.append(f"SIGKILL tracker (pid {tracker})")
        wait(lambda: all(r["state"] == "running" and r["pid"] != pid for r in c.get("/api/cameras").json()),
             60, f"{cams[0]} back")
        sleep_sampling(c, watch, 4.0)
        restarts = {p["name"]: p["restarts"] for p in c.get("/api/status").json()["processes"]}
    kids = descendants(server.pid)
    server.send_signal(signal.SIGKILL)
    server.wait(10)
    events.append(f"SIGKILL server (pid {server.pid}), {len(kids)} children")
    t0 = time.monotonic()
    while time.monotonic() - t0 < 2.0 and any(alive(k) for k in kids):
        time.sleep(0.05)
    left = [k for k in kids if alive(k)]
    for k in left:
        os.kill(k, signal.SIGKILL)
    path = sessions / "take"
    unlisted_before = {}
    for cam in cams:
        listed = set(first_column_ints(path / cam / "frames.csv").tolist())
        unlisted_before[cam] = len(stored_frames(path / cam) - listed)
    rec = reconcile_session(path, cams)
    acc = account_session(path, cams)
    reader = SessionReader(path)
    unreadable, unlisted = {}, {}
    for take in reader.cameras():
        on_disk = stored_frames(path / take.id)
        unlisted[take.id] = len(on_disk - set(take.frames.tolist()))
        bad = 0
        for f in take.frames.tolist():
            try:
                take.image(f)
            except Exception:  # noqa: BLE001 -- counted, the bar says how many
                bad += 1
        unreadable[take.id] = bad
    return {"events": events, "accounts": acc, "reconciled": rec, "unlisted_before": unlisted_before,
            "unlisted": unlisted, "unreadable": unreadable, "metrics": watch, "orphans": left, "restarts": restarts}


def fuzz(n_messages: int, tmp: Path, seed: int, per: int = 4, n_valid: int | None = None) -> dict[str, Any]:
    """Fuzz a real tracker host's PULL socket: valid frames of 2 cameras, 4 hostile messages after each."""
    rng = np.random.default_rng(seed)
    fz = Fuzzer(seed)
    rig = write_small_synthetic_rig(tmp / "fuzz-rig.yaml", n_cameras=2, fps=50.0)
    blobs_ep, frames_ep, status_ep = (f"tcp://127.0.0.1:{p}" for p in free_tcp_ports(3))
    proc = subprocess.Popen([sys.executable, "-m", "cagecap.server.tracker_host", "--rig", str(rig), "--blobs",
                             blobs_ep, "--frames", frames_ep, "--status", status_ep],
                            env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=tmp)
    ctx = zmq.Context()
    push, sub, req = ctx.socket(zmq.PUSH), ctx.socket(zmq.SUB), ctx.socket(zmq.REQ)
    for s in (push, sub, req):
        s.setsockopt(zmq.LINGER, 0)
    push.connect(blobs_ep)
    sub.setsockopt(zmq.SUBSCRIBE, b"frame3d")
    sub.connect(frames_ep)
    req.connect(status_ep)

    def status() -> dict:
        req.send_multipart(wire.encode(wire.Control("status")))
        if not req.poll(10000):
            raise SystemExit("faults: the fuzzed tracker does not answer")
        return dict(wire.decode(req.recv_multipart()).data)  # type: ignore[attr-defined]

    # the same 5 blobs in every frame: the tracker follows a steady scene, so RSS measures the fuzz
    fixed = {c: make_blobs(rng.uniform(0, 320, 5), rng.uniform(0, 256, 5), radius=np.full(5, 1.5))
             for c in ("cam0", "cam1")}

    def packet(cam: str, f: int) -> wire.BlobPacket:
        return wire.BlobPacket(cam, f, f, -1, time.time_ns(), 100.0, 50.0, 0, fixed[cam], time.time_ns())

    published = PublishedFrames(sub)

    try:
        status()
        time.sleep(0.3)
        n_valid = n_valid or max(10, n_messages // max(1, per))
        log = HostileLog()
        prev = [packet("cam0", 0), packet("cam1", 0)]
        rss = []
        t0 = time.monotonic()
        for f in range(n_valid):
            pk = [packet("cam0", f), packet("cam1", f)]
            for p in pk:
                push.send_multipart(wire.encode(p))
            send_hostile(push, fz, prev, per, ("cam0", "cam1"), log)
            prev = pk
            published.drain()
            if f == n_valid // 2:  # warmed up (allocator arenas at their plateau), once the tracker caught up
                published.wait_for(f - 1)
                rss.append(_rss_kb(proc.pid))
        wall = time.monotonic() - t0
        published.wait_for(n_valid - 2)
        rss.append(_rss_kb(proc.pid))
        st = status()
        crashed = proc.poll() is not None
    finally:
        proc.terminate()
        proc.wait(10)
        ctx.destroy(linger=0)
    cams = st["cameras"]
    counted = sum(c["received"] + c["late"] + c["duplicate"] + c["out_of_window"] for c in cams.values())
    return {"messages": sum(log.sent.values()), "valid_frames": n_valid, "wall_s": wall, "crashed": crashed,
            "missing": sorted(set(range(n_valid - 1)) - published.frames), "sent": dict(log.sent),
            "rejected": dict(st["rejected_by_reason"]),
            "packets_balanced": counted + st["pending_packets"] == 2 * n_valid + log.decodes_known,
            "unknown_ok": st["unknown_camera"] == log.decodes_unknown, "rss_growth_kb": rss[-1] - rss[0],
            "out_of_window": st["out_of_window"], "pending_packets": st["pending_packets"],
            "frames_published": len(published.frames)}


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cameras", type=int, default=3)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--fuzz", type=int, default=10000, help="hostile messages into the tracker (0: skip)")
    ap.add_argument("--seed", type=int, default=None)
    args = ap.parse_args()
    seed = args.seed if args.seed is not None else int.from_bytes(os.urandom(4), "little")
    print(f"faults: {args.cameras} synthetic cameras at {args.fps:g} Hz, seed {seed}; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (a shared machine: counts are the bars)")
    bars: list[tuple[str, bool, str]] = []
    with tempfile.TemporaryDirectory(prefix="cagecap-faults-") as d:
        tmp = Path(d)
        res = scenario(args.cameras, args.fps, tmp)
        for e in res["events"]:
            print("  event:", e)
        print(f"  supervisor restarts: {res['restarts']}")
        causes = sorted({k for a in res["accounts"].values() for k, v in a.drops.items() if v})
        head = f"  {'camera':8} {'triggered':>9} {'recorded':>8} " + " ".join(f"{c:>12}" for c in causes)
        print(head + f" {'balanced':>9} {'recovered':>9}")
        for cam, a in res["accounts"].items():
            r = res["reconciled"].get(cam)
            nrec = len(r.listed) + len(r.damaged) + len(r.torn_images) if r else 0
            print(f"  {cam:8} {a.triggered:9d} {a.recorded:8d} " + " ".join(f"{a.drops.get(c, 0):12d}" for c in causes)
                  + f" {str(a.balanced):>9} {nrec:9d}")
        w = res["metrics"]
        unacc = sum(a.drops.get("unaccounted", 0) for a in res["accounts"].values())
        bars += [
            ("every image on disk is listed", sum(res["unlisted"].values()) == 0,
             f"unlisted before reconciliation {res['unlisted_before']}, after {res['unlisted']}"),
            ("every listed frame is readable", sum(res["unreadable"].values()) == 0, f"unreadable {res['unreadable']}"),
            ("recorded + sum(drops) = triggered, nothing unaccounted",
             all(a.balanced for a in res["accounts"].values()) and unacc == 0, f"unaccounted {unacc}"),
            ("no /metrics counter decreased", not w.decreases, f"{w.samples} samples; {w.decreases[:3]}"),
            ("no child alive 2 s after the server's SIGKILL", not res["orphans"], f"alive: {res['orphans']}"),
        ]
        if args.fuzz:
            fz = fuzz(args.fuzz, tmp, seed)
            print(f"  fuzz: {fz['messages']} hostile messages between {fz['valid_frames']} valid frames of 2 cameras "
                  f"in {fz['wall_s']:.1f} s; sent by class {fz['sent']}")
            print(f"        tracker counted rejections {fz['rejected']}, out_of_window {fz['out_of_window']}")
            bars += [
                ("fuzz: every valid frame published", not fz["missing"], f"missing {fz['missing'][:10]}"),
                ("fuzz: no crash", not fz["crashed"], ""),
                ("fuzz: RSS growth < 5 MB", fz["rss_growth_kb"] < 5 * 1024, f"{fz['rss_growth_kb']} kB"),
                ("fuzz: every rejection counted by reason",
                 fz["rejected"] == {k: v for k, v in fz["sent"].items() if k != "decodes"} and fz["packets_balanced"]
                 and fz["unknown_ok"], "decoder buckets match; decodable packets all accounted"),
            ]
    print("bars:")
    for name, ok, detail in bars:
        print(f"  [{'met' if ok else 'NOT MET'}] {name}" + (f" ({detail})" if detail else ""))
    return 0 if all(ok for _, ok, _ in bars) else 1


if __name__ == "__main__":
    sys.exit(main())
