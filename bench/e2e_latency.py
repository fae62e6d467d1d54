"""End-to-end latency at 100 Hz, 8 synthetic cameras on loopback: frame available at a worker ->
3D frame published by the tracker (issue bars: p50 <= 3 ms, p99 <= 10 ms).

Eight sender processes stand in for the capture workers: each loads its camera's synthetic blobs
(synth, 0.1 px noise, 2 static reflections), waits for a common start time, and at
``T0 + k / fps`` stamps frame k as available (host_timestamp_ns) and PUSHes its BlobPacket.  The
real tracker process (track.service.run_tracker) assembles, reconstructs, tracks and PUBlishes;
a SUB in this process receives every Frame3D.  Printed: "frame available at the last
worker -> published" per frame after the warm-up (the bar), the tracker's own report (all frames),
and "due time -> received by a subscriber" (includes the senders' wake-up lateness).

With ``--curve N`` the same take runs N times plain and N times over CURVE (core.curve: the
tracker's sockets CURVE servers with their ZAP handler, each sender a CURVE client with a worker
key), interleaved so that the shared machine's load hits both alike; printed: medians and ratios.

With ``--ab VARIANT --rounds N`` the take runs N times as before and N times with one change,
interleaved, and prints medians and ratios: ``ipc`` (the blob and frame sockets over ipc://, as for
workers on the tracker's host, against tcp:// loopback), ``kernels`` (the tracker step's compiled
kernels, track.kernels, against the numpy path alone: the code before them).  The tracker process
loads the kernels before it reports ready (as a live tracker has them about a second after its
start), unless the variant runs without them.

``hosts`` (the 8 cameras sent by ``--hosts`` processes, default 2, each sending one BlobSet per frame
for its cameras, as ``cagecap worker --one-process`` does, against 8 processes of one camera each).

``--against DIR`` runs the same A/B with the tracker process of another revision (DIR holds its
``cagecap`` package, as for bench/replay.py): the code before a change, in the same run.

``--phases`` times the tracker's parts in its process (receive, zmq recv, decode, assembly, frame
building, step, publish, record, the next frame's prediction: calls, thread CPU and wall per frame,
by wrapping them) and each frame's latency segments (the last camera's frame -> sent -> its packet
received -> frame closed -> handled), printed after each run.

Run: python bench/e2e_latency.py [--frames 1000] [--curve 3] [--ab ipc|kernels|hosts [--hosts N] --rounds 3]
[--against DIR] [--phases] [--rig RIG]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path[0] = str(HERE.parent)  # the repository: bench.floors

import numpy as np  # noqa: E402
import zmq  # noqa: E402


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _dlt_floor_ms() -> float:
    """bench/track.py's floor (bench.floors): how fast this machine is right now."""
    from bench.floors import dlt_floor_ms

    return dlt_floor_ms()


def _sender(cams: list[str], paths: list[str], endpoint: str, start: Any, fps: float, first: int,
            keys: str | None = None, as_set: bool = False) -> None:
    """One sender process for ``cams``: at each due time their packets, one BlobPacket each, or with
    ``as_set`` one BlobSet of them all (what ``cagecap worker --one-process`` sends: one per host)."""
    from cagecap.core import curve, wire

    data = [np.load(p) for p in paths]
    blobs = [d["blobs"] for d in data]
    offs = [np.concatenate([[0], np.cumsum(d["counts"])]) for d in data]
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 2000)
    if keys:
        curve.CurveKeys.load(keys).client_socket(push)
    push.connect(endpoint)
    # started (imports, data, connection) -> wait for the common start time, set once all are ready
    ready, go, t0_value = start
    ready.release()
    go.wait()
    t0_ns = int(t0_value.value)
    period = 1e9 / fps
    n = offs[0].size - 1
    avails = np.zeros(n, np.int64)
    for k in range(n):
        due = t0_ns + int(k * period)
        # one sleep until the frame is due, as a worker blocks on its camera (a polling loop of
        # short sleeps would add 8 processes' wake-ups to the tracker's 2 cores); the latency
        # counts from the wake-up, so the sleep's own lateness does not enter it
        now = time.time_ns()
        if now < due:
            time.sleep((due - now) / 1e9)
        avail = time.time_ns()
        avails[k] = avail
        pkts = [wire.BlobPacket(camera_id=cam, frame=first + k, trigger=first + k, device_timestamp_ns=-1,
                                host_timestamp_ns=avail, exposure_us=float("nan"), detect_us=0.0, flags=0,
                                blobs=blobs[c][offs[c][k]:offs[c][k + 1]], sent_ns=time.time_ns())
                for c, cam in enumerate(cams)]
        for msg in [wire.BlobSet.of(pkts, sent_ns=time.time_ns())] if as_set else pkts:
            push.send_multipart(wire.encode(msg), copy=False)
    for p in paths:
        np.save(p + ".avail.npy", avails)
    push.close()
    ctx.term()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--curve", type=int, default=0, metavar="N",
                    help="compare plain and CURVE: N interleaved runs of each")
    ap.add_argument("--ab", choices=("ipc", "kernels", "hosts"), default=None,
                    help="compare the code as it is with one variant (ipc: ipc:// sockets; kernels: without them; "
                         "hosts: the cameras sent by --hosts processes, one BlobSet per frame each)")
    ap.add_argument("--against", default=None, metavar="DIR",
                    help="compare with another revision's tracker: DIR holds its cagecap package (as bench/replay.py)")
    ap.add_argument("--hosts", type=int, default=2, help="sender processes with --ab hosts (cameras split evenly)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of each side with --ab")
    ap.add_argument("--fps", type=float, default=None,
                    help="send rate (default: the rig's 100 Hz; lower it when the machine is too loaded to keep up)")
    ap.add_argument("--cold", type=int, default=0, metavar="N",
                    help="the tracker's frame (undistortion + step) in this process, N interleaved rounds of frames "
                         "back to back and of frames a period apart (as the live tracker waits for its packets)")
    ap.add_argument("--phases", action="store_true",
                    help="time the tracker's parts (receive, decode, assembly, step, publish, record) per frame")
    ap.add_argument("--rig", default="synthetic-8cam",
                    help="rig file or bundled rig name (e.g. a copy of synthetic-8cam with other tracker settings)")
    args = ap.parse_args()
    from cagecap.core import curve
    from cagecap.core.rig import load_rig, resolve_rig_path
    from cagecap.synth import SyntheticTake

    floor_ms = _dlt_floor_ms()
    rig_path = str(resolve_rig_path(args.rig))
    rig = load_rig(rig_path)
    take = SyntheticTake(rig, motion="walk", n_frames=args.frames, seed=0, static_reflections=2)
    tmp = Path(tempfile.mkdtemp(prefix="cagecap-e2e-"))
    files = {}
    for c, cam in enumerate(take.camera_ids):
        per = [take.blobs(c, int(f), noise_px=0.1) for f in take.frames]
        files[cam] = str(tmp / f"{cam}.npz")
        np.savez(files[cam], counts=np.array([b.size for b in per]), blobs=np.concatenate(per))
    if args.cold:
        return _cold(args, rig_path, take, floor_ms)
    if args.against:
        args.ab = "against"
    if args.ab:
        return _ab(args, rig_path, take, files, tmp, floor_ms)
    if not args.curve:
        res = run_once(args, rig_path, take, files, tmp / "out", None)
        _print(res, args, floor_ms)
        _print_phases(res)
        return 0
    keys = tmp / "keys"
    curve.init_keys(keys)
    curve.add_worker(keys, "bench", take.camera_ids)
    runs: dict[str, list[dict]] = {"plain": [], "curve": []}
    for r in range(args.curve):
        for name in ("plain", "curve") if r % 2 == 0 else ("curve", "plain"):
            res = run_once(args, rig_path, take, files, tmp / f"out-{name}-{r}", str(keys) if name == "curve" else None)
            runs[name].append(res)
            e2e = res["e2e"]
            print(f"  round {r + 1} {name:5s}: {res['published']} frames published, frame at last worker -> published "
                  f"p50 {np.percentile(e2e, 50):.2f} ms, p99 {np.percentile(e2e, 99):.2f} ms", flush=True)
    med = {k: {q: float(np.median([np.percentile(x["e2e"], q) for x in v])) for q in (50, 99)} for k, v in runs.items()}
    p, c = med["plain"], med["curve"]
    print(f"{args.curve} interleaved rounds of {args.frames} frames at {args.fps or rig.fps:g} Hz each (medians over "
          "rounds; the machine may be "
          f"shared; DLT floor {floor_ms:.3f} ms before, {_dlt_floor_ms():.3f} ms after, 0.11 ms quiet):")
    print(f"  plain: frame at the last worker -> published p50 {p[50]:.2f} ms, p99 {p[99]:.2f} ms")
    print(f"  CURVE: frame at the last worker -> published p50 {c[50]:.2f} ms, p99 {c[99]:.2f} ms")
    print(f"  ratio CURVE/plain: p50 x{c[50] / p[50]:.3f}, p99 x{c[99] / p[99]:.3f} (bar: within 10 %, x1.10)")
    return 0


def _ab(args: argparse.Namespace, rig_path: str, take: object, files: dict[str, str], tmp: Path,
        floor_ms: float) -> int:
    """``--ab``: the code as it is ("base") and one variant, interleaved rounds; medians and ratios."""
    variant = {"ipc": {"transport": "ipc"}, "kernels": {"kernels": False}, "hosts": {"hosts": args.hosts},
               "against": {"against": args.against}}[args.ab]
    names = {"ipc": ("tcp://127.0.0.1", "ipc://"), "kernels": ("compiled kernels", "numpy path (before)"),
             "hosts": ("8 senders, a packet per camera", f"{args.hosts} sender(s), a BlobSet per frame"),
             "against": ("this code", f"the tracker of {args.against}")}[args.ab]
    runs: dict[str, list[dict]] = {"base": [], "variant": []}
    for r in range(args.rounds):
        for side in ("base", "variant") if r % 2 == 0 else ("variant", "base"):
            res = run_once(args, rig_path, take, files, tmp / f"out-{side}-{r}", None,
                           **(variant if side == "variant" else {}))
            runs[side].append(res)
            e2e = res["e2e"]
            name = names[side == "variant"]
            cpu = res["report"].get("timings_ms", {}).get("reconstruct_track_cpu", {}).get("p50", float("nan"))
            print(f"  round {r + 1} {name}: {res['published']} frames published, frame at last worker -> published "
                  f"p50 {np.percentile(e2e, 50):.2f} ms, p99 {np.percentile(e2e, 99):.2f} ms (of which frame closed -> "
                  f"published p50 {np.percentile(res['tracker_part'], 50):.2f} ms); tracker CPU p50 {cpu:.2f} ms",
                  flush=True)
            _print_phases(res)
    med = {k: {q: float(np.median([np.percentile(x["e2e"], q) for x in v])) for q in (50, 99)} for k, v in runs.items()}
    after = _dlt_floor_ms()
    print(f"{args.rounds} interleaved rounds of {args.frames} frames each (medians over rounds; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores, the machine shared; DLT floor {floor_ms:.3f} ms "
          f"before, {after:.3f} ms after; the bars hold in a run whose floor is <= 0.12 ms):")
    for side, name in zip(("base", "variant"), names):
        m = med[side]
        print(f"  {name}: frame at the last worker -> published p50 {m[50]:.2f} ms, p99 {m[99]:.2f} ms "
              f"(bars p50 <= 1.0 ms, p99 <= 2.5 ms)")
    b, v = med["base"], med["variant"]
    print(f"  ratio {names[1]} / {names[0]}: p50 x{v[50] / b[50]:.3f}, p99 x{v[99] / b[99]:.3f}")
    return 0


def _cold(args: argparse.Namespace, rig_path: str, take: Any, floor_ms: float) -> int:
    """``--cold``: the live tracker's per-frame work (track.pipeline.FramePipeline.process: the frame's
    blobs, undistortion, the step; then, off the clock, the final frames and the next prediction, as
    the service does) on this take in this process, frames back to back ("warm") against frames one
    period apart ("idle", a sleep before each, as the tracker process sleeps in its poll between frames
    while the workers and everything else on the machine run) and frames a period apart with the tracker
    readied 1.5 ms before each ("ready": its predictions and the first stage run once on the last frame,
    as track.service does live), interleaved; thread CPU per frame."""
    from types import SimpleNamespace

    from cagecap.core.rig import load_rig
    from cagecap.track import kernels
    from cagecap.track.assembly import AssembledFrame
    from cagecap.track.config import TrackerConfig
    from cagecap.track.service import FramePipeline

    kernels.load()
    rig = load_rig(rig_path)
    cfg = TrackerConfig.from_mapping(dict(rig.tracker), rig.source_path)
    frames = [AssembledFrame(int(f), [SimpleNamespace(blobs=take.blobs(c, int(f), noise_px=0.1))  # type: ignore[misc]
                                      for c in range(len(take.camera_ids))], 0) for f in take.frames]
    period = 1.0 / float(args.fps or rig.fps)
    res: dict[str, list[float]] = {"warm": [], "idle": [], "ready": []}
    ahead = min(1.5e-3, period / 2)
    for r in range(args.cold):
        for mode in list(res) if r % 2 == 0 else list(res)[::-1]:
            pipe = FramePipeline(rig, cfg, realtime=False)
            cpu = []
            for k, fr in enumerate(frames):
                if mode == "idle":
                    time.sleep(period)
                elif mode == "ready":
                    time.sleep(period - ahead)
                    pipe.tracker.prepare()
                    if k:
                        pipe.frame_blobs(frames[k - 1].packets)
                    time.sleep(ahead)
                c0 = time.thread_time_ns()
                pipe.process(fr)
                c1 = time.thread_time_ns()
                pipe.tracker.pop_final()
                if mode != "ready":
                    pipe.tracker.prepare()
                if k >= args.warmup:
                    cpu.append((c1 - c0) / 1e6)
            res[mode].append(float(np.median(cpu)))
            print(f"  round {r + 1} {mode}: frame (undistortion + step) CPU p50 {res[mode][-1]:.3f} ms", flush=True)
    after = _dlt_floor_ms()
    w, i, y = (float(np.median(res[m])) for m in ("warm", "idle", "ready"))
    print(f"{args.cold} interleaved rounds of {len(frames)} frames, {len(take.camera_ids)} cameras (medians over "
          f"rounds; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; DLT floor {floor_ms:.3f} ms "
          f"before, {after:.3f} ms after):")
    print(f"  frames back to back: CPU p50 {w:.3f} ms ({w / floor_ms:.1f}x the floor); a period apart: {i:.3f} ms "
          f"({i / floor_ms:.1f}x), x{i / w:.2f} (the caches the idle period lets other processes take); a period "
          f"apart, readied 1.5 ms ahead: {y:.3f} ms ({y / floor_ms:.1f}x), x{y / i:.2f} of idle")
    return 0


def _tracker(fields: dict, ready: object, kernels: bool = True, against: str | None = None) -> None:
    """The tracker process: ``fields`` of a TrackerSpec (built here, after ``against``, another revision's
    package folder, is first on the path: nothing of cagecap is imported before)."""
    if against:
        sys.path.insert(0, against)
    from cagecap.track.service import TrackerSpec

    spec = TrackerSpec(**fields)
    prof = os.environ.get("CAGECAP_BENCH_PYSPY")
    if prof:  # sample the tracker process (py-spy, collapsed stacks), idle time left out
        import subprocess

        subprocess.Popen([os.environ.get("CAGECAP_PYSPY", "py-spy"), "record", "-p", str(os.getpid()), "-r", "1000",
                          "-f", "raw", "-o", prof, "--nonblocking"], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    if kernels:  # as a live tracker has them once its background load is done
        from cagecap.track import kernels as k

        k.load()
    else:
        os.environ["CAGECAP_TRACK_KERNELS"] = "0"
    from cagecap.track.service import run_tracker

    phases = os.environ.get("CAGECAP_BENCH_PHASES")
    dump = _instrument() if phases else None
    run_tracker(spec, on_ready=lambda svc: ready.set())  # type: ignore[arg-type, attr-defined]
    if dump is not None and phases:
        Path(phases).write_text(json.dumps(dump()))


# the tracker's parts timed by --phases: (owner, attribute, label); inclusive times, nested
_PHASES = (("cagecap.track.service:TrackerService", "_read_packets", "receive: all"),
           ("zmq:Socket", "recv_multipart", "receive: zmq recv"),
           ("cagecap.core.wire:SafeDecoder", "__call__", "receive: decode"),
           ("cagecap.track.assembly:FrameAssembler", "add", "receive: assembler.add"),
           ("zmq:Poller", "poll", "poll (idle)"),
           ("cagecap.track.assembly:FrameAssembler", "pop_ready", "assembly: pop_ready"),
           ("cagecap.track.service:TrackerService", "_handle", "frame: all"),
           ("cagecap.track.service:FramePipeline", "frame_blobs", "frame: frame_blobs"),
           ("cagecap.track.tracking:Tracker", "step", "frame: step"),
           ("cagecap.track.service:FramePipeline", "labels", "frame: labels"),
           ("cagecap.track.service:TrackerService", "_publish", "frame: publish"),
           ("cagecap.core.wire", "encode", "publish: encode"),
           ("zmq:Socket", "send_multipart", "publish: zmq send"),
           ("cagecap.track.tracking:Tracker", "pop_final", "frame: pop_final"),
           ("cagecap.track.service:TrackerService", "_record", "frame: record"),
           ("cagecap.track.tracking:Tracker", "prepare", "frame: prepare next"))


def _instrument() -> Any:
    """Wrap the tracker's parts (:data:`_PHASES`) with CPU / wall counters; returns a function giving
    ``{label: [calls, cpu_ns, wall_ns]}`` (thread CPU of the calling thread)."""
    import functools
    import importlib

    acc: dict[str, list[int]] = {}
    for owner, attr, label in _PHASES:
        mod, _, cls = owner.partition(":")
        obj: Any = importlib.import_module(mod)
        if cls:
            obj = getattr(obj, cls)
        fn = getattr(obj, attr)
        slot = acc.setdefault(label, [0, 0, 0])

        def wrap(fn: Any, slot: list[int] = slot) -> Any:
            @functools.wraps(fn)
            def timed(*a: Any, **k: Any) -> Any:
                c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
                try:
                    return fn(*a, **k)
                finally:
                    slot[0] += 1
                    slot[1] += time.thread_time_ns() - c0
                    slot[2] += time.perf_counter_ns() - t0
            return timed

        if label == "frame: all":  # and each frame's times, for the segments of its latency
            fn = _segments(fn, acc)
        elif label == "receive: assembler.add":
            fn = _arrivals(fn, acc)
        setattr(obj, attr, wrap(fn))
        if not cls:  # a module function: also where it was imported by name
            for m in list(sys.modules.values()):
                if getattr(m, attr, None) is fn and getattr(m, "__name__", "").startswith("cagecap"):
                    setattr(m, attr, getattr(obj, attr))
    return lambda: acc


def _arrivals(fn: Any, acc: dict) -> Any:
    """FrameAssembler.add, noting per frame the arrival (monotonic ns, taken after its recv) of the packet
    sent last and of the packet sent first, with their send stamps."""
    seen: dict[int, list[int]] = acc.setdefault("arrivals", {})

    def add(self: Any, p: Any, now_ns: int) -> Any:
        r = seen.get(p.frame)
        if r is None:
            seen[p.frame] = [p.sent_ns, now_ns, p.sent_ns, now_ns]
        elif p.sent_ns >= r[0]:
            r[0], r[1] = p.sent_ns, now_ns
        elif p.sent_ns < r[2]:
            r[2], r[3] = p.sent_ns, now_ns
        return fn(self, p, now_ns)
    return add


def _segments(fn: Any, acc: dict) -> Any:
    """TrackerService._handle, noting per frame (wall ns): the last camera's host stamp and send stamp,
    its last packet's arrival, the frame's closing, the start and end of its handling."""
    rows: list[list[int]] = acc.setdefault("segments", [])
    seen: dict[int, list[int]] = acc.setdefault("arrivals", {})

    def handle(self: Any, fr: Any) -> Any:
        off = time.time_ns() - time.monotonic_ns()
        t0 = time.time_ns()
        r = fn(self, fr)
        pk = [p for p in fr.packets if p is not None]
        a = seen.pop(fr.frame, None)
        if pk and a is not None:
            rows.append([fr.frame, max(p.host_timestamp_ns for p in pk), a[0], a[1] + off, fr.closed_ns + off, t0,
                         time.time_ns(), a[3] + off - a[2]])
        return r
    return handle


def run_once(args: argparse.Namespace, rig_path: str, take: object, files: dict[str, str], out: Path,
             keys: str | None, transport: str = "tcp", kernels: bool = True, hosts: int = 0,
             against: str | None = None) -> dict:
    """One run of the take through a fresh tracker process; with ``keys`` (a server key folder with a
    worker ``bench``) every socket speaks CURVE; ``transport`` "ipc": ipc:// sockets in ``out``'s folder;
    ``kernels`` False: the tracker without its compiled kernels; ``hosts`` N > 0: N sender processes,
    each sending one BlobSet per frame for its share of the cameras (else one process per camera);
    ``against``: the tracker of another revision (its cagecap package's folder)."""
    from cagecap.core import curve, wire
    from cagecap.core.rig import load_rig
    from cagecap.track.service import TrackerSpec

    cams = list(files)
    fps = float(args.fps or load_rig(rig_path).fps)
    first = int(take.frames[0])  # type: ignore[attr-defined]
    if transport == "ipc":
        blobs_ep, frames_ep = f"ipc://{out.parent}/{out.name}-blobs.ipc", f"ipc://{out.parent}/{out.name}-frames.ipc"
    else:
        blobs_ep, frames_ep = f"tcp://127.0.0.1:{_port()}", f"tcp://127.0.0.1:{_port()}"
    spawn = mp.get_context("spawn")
    spec = TrackerSpec(rig_path=rig_path, blobs_endpoint=blobs_ep, frames_endpoint=frames_ep,
                       out=str(out), seconds=args.frames / fps + 30, idle_exit_s=1.5, keys=keys)
    ready = spawn.Event()
    phases = out.parent / f"{out.name}-phases.json"
    if getattr(args, "phases", False):
        os.environ["CAGECAP_BENCH_PHASES"] = str(phases)
    fields = {f: getattr(spec, f) for f in spec.__dataclass_fields__}
    tracker = spawn.Process(target=_tracker, args=(fields, ready, kernels, against), name="tracker")
    tracker.start()
    os.environ.pop("CAGECAP_BENCH_PHASES", None)
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"frame3d")
    if keys:  # a subscriber with the server's own key (admitted)
        curve.CurveKeys.load(keys).client_socket(sub)
    sub.connect(frames_ep)
    # on a loaded machine the tracker's start-up (imports) takes seconds: never time it
    if not ready.wait(120):
        raise SystemExit("the tracker did not start within 120 s")
    time.sleep(1.0)  # the slow joiner
    worker_keys = str(Path(keys) / curve.WORKERS_DIR / "bench") if keys else None
    start = (spawn.Semaphore(0), spawn.Event(), spawn.Value("q", 0))
    groups = [cams[h::hosts] for h in range(hosts)] if hosts else [[c] for c in cams]
    senders = [spawn.Process(target=_sender, args=(g, [files[c] for c in g], blobs_ep, start, fps, first,
                                                   worker_keys, bool(hosts)), name=f"send-{h}")
               for h, g in enumerate(groups)]
    for p in senders:
        p.start()
    for _ in senders:  # every sender up (on a loaded machine a spawn takes seconds), then a common start
        start[0].acquire()
    t0 = time.time_ns() + int(0.5e9)
    start[2].value = t0
    start[1].set()
    lat: dict[int, float] = {}
    published: dict[int, int] = {}
    closed: dict[int, int] = {}
    complete = 0
    deadline = time.time() + 4 + args.frames / fps + 20
    while time.time() < deadline and len(lat) < args.frames:
        if not sub.poll(500):
            if all(not p.is_alive() for p in senders) and not tracker.is_alive():
                break  # the tracker exits once idle (idle_exit_s): everything it had is published
            continue
        recv = time.time_ns()
        msg = wire.decode(sub.recv_multipart())
        if isinstance(msg, wire.Frame3D):
            k = msg.frame - first
            lat[k] = (recv - (t0 + k * 1e9 / fps)) / 1e6
            published[k] = msg.published_ns
            closed[k] = msg.received_ns  # the frame closed (its last packet in), wall clock
            complete += msg.cameras_reported == len(cams)
    for p in senders:
        p.join(10)
    tracker.join(60)
    if tracker.is_alive():
        tracker.terminate()
    sub.close()
    ctx.term()
    keep = np.array([v for k, v in lat.items() if k >= args.warmup])
    # frame available at its last worker (the frame cannot be complete before) -> published
    avail = np.max([np.load(files[c] + ".avail.npy") for c in cams], axis=0)
    e2e = np.array([(published[k] - avail[k]) / 1e6 for k in sorted(published) if k >= args.warmup])
    # the part from the frame's closing (its last packet received and decoded) to publishing
    tracker_part = np.array([(published[k] - closed[k]) / 1e6 for k in sorted(published)
                             if k >= args.warmup])
    report = json.loads((out / "report.json").read_text()) if (out / "report.json").is_file() else {}
    return {"e2e": e2e, "tracker_part": tracker_part, "keep": keep, "published": len(lat), "complete": complete,
            "report": report, "n_cams": len(cams),
            "phases": json.loads(phases.read_text()) if phases.is_file() else {}}


def _print_phases(res: dict) -> None:
    """The tracker's parts per frame (means over the run: calls, thread CPU and wall per frame)."""
    ph, n = res.get("phases") or {}, max(1, res["published"])
    if not ph:
        return
    seg = np.array(ph.pop("segments", []), dtype=np.int64)
    ph.pop("arrivals", None)
    print(f"the tracker's parts, per frame published ({n} frames; inclusive, nested; instrumented: each timed "
          "call adds about 1 us):")
    if seg.size:
        seg = seg[seg[:, 0] >= seg[0, 0] + 100]  # after the warm-up
        names = ("last camera's frame -> sent", "sent -> its packet received", "received -> frame closed",
                 "closed -> handled", "handling (step, publish, record)")
        parts = "; ".join(f"{nm} {np.percentile((seg[:, i + 2] - seg[:, i + 1]) / 1e6, 50):.3f}"
                          for i, nm in enumerate(names))
        parts += f" (the packet sent first: sent -> received {np.percentile(seg[:, 7] / 1e6, 50):.3f})"
        print(f"  per frame, p50 ms: {parts}")
    for label, (calls, cpu, wall) in ph.items():
        print(f"  {label:24s} {calls / n:6.2f} calls  CPU {cpu / n / 1e3:8.1f} us  wall {wall / n / 1e3:8.1f} us")


def _print(res: dict, args: argparse.Namespace, floor_ms: float) -> None:
    e2e, keep, report = res["e2e"], res["keep"], res["report"]
    t = report.get("timings_ms", {})
    host = t.get("frame_at_host_to_published", {})
    proc = t.get("reconstruct_track", {})
    cpu = t.get("reconstruct_track_cpu", {})
    print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; {res['published']} of {args.frames} "
          f"frames published, {res['complete']} with all {res['n_cams']} cameras")
    print(f"tracker report (all frames, start-up included): frame at host -> published p50 "
          f"{host.get('p50', float('nan')):.2f} ms, p99 {host.get('p99', float('nan')):.2f} ms; reconstruct+track p50 "
          f"{proc.get('p50', float('nan')):.2f} ms, p99 {proc.get('p99', float('nan')):.2f} ms wall, "
          f"CPU p50 {cpu.get('p50', float('nan')):.2f} ms")
    print(f"machine speed: batched DLT of 40 points {floor_ms:.3f} ms before the run, {_dlt_floor_ms():.3f} ms after "
          "(0.11 ms on this machine when quiet; the figures scale with it)")
    if e2e.size:
        print(f"frame available at the last worker -> 3D frame published: p50 {np.percentile(e2e, 50):.2f} ms, "
              f"p99 {np.percentile(e2e, 99):.2f} ms, max {e2e.max():.2f} ms over {e2e.size} frames after "
              f"{args.warmup} warm-up frames (bars p50 <= 1.0 ms, p99 <= 2.5 ms in a run whose floor is <= 0.12 ms); "
              f"of which frame closed -> published p50 {np.percentile(res['tracker_part'], 50):.2f} ms")
    if keep.size:
        print(f"subscriber: due time -> received p50 {np.percentile(keep, 50):.2f} ms, "
              f"p99 {np.percentile(keep, 99):.2f} ms, max {keep.max():.2f} ms (after {args.warmup} warm-up frames)")


if __name__ == "__main__":
    sys.exit(main())
