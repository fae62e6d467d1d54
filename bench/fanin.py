"""Fan-in benchmark: 8 senders x 120 Hz of BlobPackets (30 blobs) into one PULL over tcp loopback.

Each sender is its own process (like capture workers) and stamps ``sent_ns`` just before
``send_multipart``; the receiver decodes every packet with the real wire code and records
receive - sent latency.  Baseline in the same run: one sender of raw bytes of the same size,
no encode/decode.  With ``--curve N`` the fan-in runs N times plain and N times with CURVE
(core.curve: the receiver a CURVE server with its ZAP handler, each sender a CURVE client with a
worker key), interleaved so that the shared machine's load hits both alike, and prints the
ratios.  Usage: python bench/fanin.py [--senders 8] [--fps 120] [--seconds 5] [--blobs 30] [--curve 3]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

# bench/detect.py would shadow the detect package when this file runs as a script
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
import zmq  # noqa: E402
from cagecap.core import curve, wire  # noqa: E402
from cagecap.core.blobs import make_blobs  # noqa: E402


def sender(endpoint: str, cam: str, fps: float, seconds: float, n_blobs: int, raw: bool,
           keys: str | None = None) -> None:
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 1000)
    push.setsockopt(zmq.SNDHWM, 1000)
    if keys:
        curve.CurveKeys.load(keys).client_socket(push)
    push.connect(endpoint)
    rng = np.random.default_rng(0)
    blobs = make_blobs(rng.uniform(0, 1280, n_blobs), rng.uniform(0, 1024, n_blobs), area=np.full(n_blobs, 12.0))
    time.sleep(0.5)  # let every sender connect
    period = 1.0 / fps
    t0 = time.perf_counter()
    k = 0
    dropped = 0
    while time.perf_counter() - t0 < seconds:
        due = t0 + k * period
        wait = due - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        now = time.time_ns()
        if raw:
            frames: list = [b"raw", now.to_bytes(8, "little"), blobs.tobytes()]
        else:
            frames = wire.encode(wire.BlobPacket(cam, k, k, -1, now, 500.0, 800.0, 0, blobs, sent_ns=time.time_ns()))
        try:
            push.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:
            dropped += 1
        k += 1
    push.send_multipart([b"done", str(dropped).encode()])
    push.close()
    ctx.term()


def run(senders: int, fps: float, seconds: float, n_blobs: int, raw: bool, keys_dir: str | None = None) -> dict:
    """One fan-in; with ``keys_dir`` (a server key folder with a worker ``bench``) over CURVE."""
    ctx = zmq.Context()
    keys = curve.CurveKeys.load(keys_dir) if keys_dir else None
    zap = keys.zap(ctx) if keys is not None else None
    pull = ctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    if keys is not None:
        keys.server_socket(pull)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    mpc = mp.get_context("spawn")
    worker_keys = f"{keys_dir}/{curve.WORKERS_DIR}/bench" if keys_dir else None
    procs = [mpc.Process(target=sender, args=(f"tcp://127.0.0.1:{port}", f"cam{i}", fps, seconds, n_blobs, raw,
                                              worker_keys))
             for i in range(senders)]
    for p in procs:
        p.start()
    lat: list[int] = []
    done = 0
    dropped = 0
    decode = wire.SafeDecoder()
    warmup = int(fps * 0.5)  # the first half second of each sender (CURVE or TCP handshakes) is not timed
    cpu0 = time.process_time()
    while done < senders and pull.poll(60000):  # a spawn takes seconds on a loaded machine
        frames = pull.recv_multipart(copy=False)
        now = time.time_ns()
        head = bytes(frames[0].buffer)
        if head == b"done":
            done += 1
            dropped += int(bytes(frames[1].buffer))
            continue
        if raw:
            lat.append(now - int.from_bytes(bytes(frames[1].buffer), "little"))
        else:
            msg = decode(frames)
            if isinstance(msg, wire.BlobPacket) and msg.frame >= warmup:  # steady state: after connecting
                lat.append(now - msg.sent_ns)
    cpu = time.process_time() - cpu0
    for p in procs:
        p.join(10)
    pull.close(0)
    if zap is not None:
        zap.close()
    ctx.term()
    a = np.array(lat) / 1e6 if lat else np.full(1, np.nan)
    return {"received": len(lat), "expected": int(senders * fps * seconds), "dropped": dropped,
            "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(np.nanmax(a)), "receiver_cpu_pct": 100 * cpu / seconds, "rejected": decode.rejected}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--senders", type=int, default=8)
    ap.add_argument("--fps", type=float, default=120.0)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--blobs", type=int, default=30)
    ap.add_argument("--curve", type=int, default=0, metavar="N",
                    help="compare plain and CURVE: N interleaved runs of each (--seconds each)")
    a = ap.parse_args()
    if a.curve:
        compare_curve(a.senders, a.fps, a.seconds, a.blobs, a.curve)
        return
    base = run(1, a.fps, min(a.seconds, 3.0), a.blobs, raw=True)
    res = run(a.senders, a.fps, a.seconds, a.blobs, raw=False)
    print(f"baseline: 1 raw sender x {a.fps:g} Hz: p50 {base['p50_ms']:.3f} ms, p99 {base['p99_ms']:.3f} ms")
    print(f"fan-in: {a.senders} senders x {a.fps:g} Hz, {a.blobs} blobs/packet "
          f"({36 * a.blobs + 200} B): received {res['received']} (about {res['expected']} sent), "
          f"send drops {res['dropped']}, rejected {res['rejected']}")
    print(f"  send->receive latency p50 {res['p50_ms']:.3f} ms, p99 {res['p99_ms']:.3f} ms, max {res['max_ms']:.2f} ms"
          f"  (x{res['p50_ms'] / base['p50_ms']:.2f} / x{res['p99_ms'] / base['p99_ms']:.2f} the baseline)")
    print(f"  receiver CPU {res['receiver_cpu_pct']:.1f} % of one core for {a.senders * a.fps:g} packets/s")


def cpu_per_packet(n_blobs: int, keys_dir: str | None, n: int = 20000) -> float:
    """CPU µs of this process (both ends and ZeroMQ's I/O threads) per packet PUSHed and PULLed over
    tcp loopback, encode and decode included: a figure the machine's load hardly moves, unlike
    latency percentiles."""
    ctx = zmq.Context()
    server = curve.CurveKeys.load(keys_dir) if keys_dir else None
    zap = server.zap(ctx) if server is not None else None
    pull, push = ctx.socket(zmq.PULL), ctx.socket(zmq.PUSH)
    for s in (pull, push):
        s.setsockopt(zmq.LINGER, 0)
    if server is not None:
        server.server_socket(pull)
        curve.CurveKeys.load(f"{keys_dir}/{curve.WORKERS_DIR}/bench").client_socket(push)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    push.connect(f"tcp://127.0.0.1:{port}")
    rng = np.random.default_rng(0)
    blobs = make_blobs(rng.uniform(0, 1280, n_blobs), rng.uniform(0, 1024, n_blobs), area=np.full(n_blobs, 12.0))
    decode = wire.SafeDecoder()

    def one(k: int) -> None:
        push.send_multipart(wire.encode(wire.BlobPacket("cam0", k, k, -1, 0, 500.0, 800.0, 0, blobs)), copy=False)
        decode(pull.recv_multipart(copy=False))

    for k in range(200):  # handshake and warm-up
        one(k)
    c0 = time.process_time()
    for k in range(n):
        one(k)
    cpu = time.process_time() - c0
    pull.close(0)
    push.close(0)
    if zap is not None:
        zap.close()
    ctx.term()
    return 1e6 * cpu / n


def compare_curve(senders: int, fps: float, seconds: float, n_blobs: int, rounds: int) -> None:
    """Plain and CURVE fan-ins interleaved (plain, curve, plain, ...): medians and their ratios."""
    with tempfile.TemporaryDirectory() as d:
        curve.init_keys(d)
        curve.add_worker(d, "bench", [f"cam{i}" for i in range(senders)])
        runs: dict[str, list[dict]] = {"plain": [], "curve": []}
        cpu: dict[str, list[float]] = {"plain": [], "curve": []}
        for r in range(rounds):
            for name in ("plain", "curve") if r % 2 == 0 else ("curve", "plain"):
                cpu[name].append(cpu_per_packet(n_blobs, d if name == "curve" else None))
        cp, cc = float(np.median(cpu["plain"])), float(np.median(cpu["curve"]))
        print(f"CPU per packet (push + pull + encode + decode, one process, {rounds} interleaved rounds, median): "
              f"plain {cp:.1f} us, CURVE {cc:.1f} us: CURVE adds {cc - cp:.1f} us per packet "
              f"(x{cc / cp:.2f}); per 8-camera frame {8 * (cc - cp) / 1000:.3f} ms of CPU", flush=True)
        for r in range(rounds):
            for name in ("plain", "curve") if r % 2 == 0 else ("curve", "plain"):
                res = run(senders, fps, seconds, n_blobs, raw=False, keys_dir=d if name == "curve" else None)
                runs[name].append(res)
                print(f"  round {r + 1} {name:5s}: received {res['received']}/{res['expected']}, p50 "
                      f"{res['p50_ms']:.3f} ms, p99 {res['p99_ms']:.3f} ms, "
                      f"receiver CPU {res['receiver_cpu_pct']:.1f} %", flush=True)
    med = {k: {m: float(np.nanmedian([x[m] for x in v])) for m in ("p50_ms", "p99_ms", "receiver_cpu_pct", "received")}
           for k, v in runs.items()}
    p, c = med["plain"], med["curve"]
    print(f"fan-in {senders} x {fps:g} Hz, {n_blobs} blobs, {rounds} interleaved rounds of {seconds:g} s each "
          "(medians; the machine may be shared):")
    print(f"  plain: p50 {p['p50_ms']:.3f} ms, p99 {p['p99_ms']:.3f} ms, receiver CPU {p['receiver_cpu_pct']:.1f} %")
    print(f"  CURVE: p50 {c['p50_ms']:.3f} ms, p99 {c['p99_ms']:.3f} ms, receiver CPU {c['receiver_cpu_pct']:.1f} %")
    print(f"  ratio CURVE/plain: p50 x{c['p50_ms'] / p['p50_ms']:.2f}, p99 x{c['p99_ms'] / p['p99_ms']:.2f}, "
          f"receiver CPU x{c['receiver_cpu_pct'] / max(p['receiver_cpu_pct'], 1e-9):.2f}, "
          f"received x{c['received'] / max(p['received'], 1):.3f}")


if __name__ == "__main__":
    main()
