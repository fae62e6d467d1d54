"""Added latency of the NatNet and LSL streams beyond cagecap's own ZeroMQ publish.

    python bench/streams.py [--frames 600] [--fps 100]

A tracker (thread of this process) is fed a synthetic walk at ``--fps``; a StreamBridge runs in a
process of its own (as in ``serve``/``demo``); three client processes receive the same frames: a
plain ZeroMQ SUB (the floor: what any subscriber of our publish sees), the ``natnet`` PyPI client
(unicast) and a pylsl inlet.  Each client stamps every frame on arrival (host wall clock); the
latency of a frame is arrival - Frame3D.published_ns.  Printed: p50/p99 per client, the floor's
p50 and each stream's p50 minus the floor's (the bar: <= 0.5 ms), frames received (>= 99 %).
The machine is shared: run it twice and read the ratio to the floor, not absolute numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

ZMQ_CLIENT = r"""
import json, sys, time, zmq, msgpack
ctx = zmq.Context(); s = ctx.socket(zmq.SUB); s.setsockopt(zmq.SUBSCRIBE, b"frame3d"); s.connect(sys.argv[1])
print("ready", flush=True); out = []; last = time.monotonic()
while time.monotonic() - last < float(sys.argv[2]):
    if s.poll(100):
        f = s.recv_multipart(); t = time.time_ns()
        out.append((msgpack.unpackb(f[1])["frame"], t)); last = time.monotonic()
print(json.dumps(out))
"""

# NatNet and LSL receivers that stamp a frame the moment it arrives (blocking reads, nothing else):
# the natnet PyPI client (tests/track/test_natnet.py checks its contents) polls and parses in Python
# threads, which would measure the client, not the stream
NATNET_CLIENT = r"""
import json, socket, struct, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0)); s.settimeout(float(sys.argv[2]))
srv = ("127.0.0.1", int(sys.argv[1]))
while True:  # connect until the server answers (NAT_SERVERINFO)
    s.sendto(struct.pack("<HH", 0, 5) + b"Ping\\0", srv)
    try:
        if struct.unpack_from("<H", s.recv(65535))[0] == 1:
            break
    except socket.timeout:
        pass
s.sendto(struct.pack("<HH", 10, 1) + b"\\0", srv)  # keep-alive: unicast frames to this socket
print("ready", flush=True); out = []
try:
    while True:
        d = s.recv(65535); t = time.time_ns()
        if struct.unpack_from("<H", d)[0] == 7:
            out.append((struct.unpack_from("<I", d, 4)[0], t))
            if len(out) % 100 == 0:
                s.sendto(struct.pack("<HH", 10, 1) + b"\0", srv)
except socket.timeout:
    pass
print(json.dumps(out))
"""

LSL_CLIENT = r"""
import json, sys, time, pylsl
info = pylsl.resolve_byprop("name", sys.argv[1] + " markers", 1, 15.0)[0]
inlet = pylsl.StreamInlet(info); inlet.open_stream(5.0)
print("ready", flush=True); out = []
while True:
    sample, ts = inlet.pull_sample(timeout=float(sys.argv[2])); t = time.time_ns()
    if ts is None:
        break
    out.append((int(sample[0]), t))
print(json.dumps(out))
"""

BRIDGE = r"""
import sys, time, json
from cagecap.track.streams import StreamBridge
from cagecap.track.natnet import NatNetConfig
from cagecap.track.lsl_stream import LslConfig
b = StreamBridge(sys.argv[1], natnet=NatNetConfig(command_port=int(sys.argv[2]), data_port=int(sys.argv[3]),
                 multicast_group=""), lsl=LslConfig(slots=64))
print("ready", flush=True)
sys.stdin.readline()
print(json.dumps(b.report()), flush=True)
b.close()
"""


def _udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--fps", type=float, default=100.0)
    args = ap.parse_args()
    from cagecap.core import wire
    from cagecap.core.rig import load_rig
    from cagecap.synth import SyntheticTake
    from cagecap.track.lsl_stream import loopback_config

    from tests.conftest import live_tracker
    from tests.stream_feed import feed, tracker_spec

    env = dict(os.environ, LSLAPICFG=loopback_config(), PYTHONPATH=str(REPO))
    rig = load_rig("synthetic-8cam")
    n = args.frames
    take = SyntheticTake(rig, motion="walk", n_frames=n + 1, seed=41)
    cmd_port, data_port = _udp_port(), _udp_port()
    with tempfile.TemporaryDirectory() as tmp, live_tracker(tracker_spec(rig, Path(tmp), n + 1), (b"frame3d",)) as lt:
        ep = lt.svc.frames_endpoint
        bridge = subprocess.Popen([sys.executable, "-c", BRIDGE, ep, str(cmd_port), str(data_port)], env=env,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert bridge.stdout is not None and bridge.stdout.readline().strip() == "ready"
        feed(lt.push, take, 1, args.fps)  # the first frame: the SceneDescription makes the LSL outlet
        time.sleep(1.0)
        def client(code: str, *argv: str) -> subprocess.Popen:
            return subprocess.Popen([sys.executable, "-c", code, *argv], stdout=subprocess.PIPE, text=True, env=env)

        clients = {"zeromq": client(ZMQ_CLIENT, ep, "3"), "natnet": client(NATNET_CLIENT, str(cmd_port), "3"),
                   "lsl": client(LSL_CLIENT, rig.name, "3")}
        for p in clients.values():
            assert p.stdout is not None
            p.stdout.readline()
        time.sleep(1.0)
        feed(lt.push, take, n + 1, args.fps, on_frame=lambda f: lt.drain(0))
        lt.thread.join(60)
        lt.drain(300)
        outs = {k: p.communicate(timeout=120)[0] for k, p in clients.items()}
        report = bridge.communicate("\n", timeout=30)[0]
    published = {m.frame: m.published_ns for m in lt.got if isinstance(m, wire.Frame3D) and m.frame >= 1}
    arrivals = {k: {int(f): int(t) for f, t in json.loads(out.strip().splitlines()[-1])} for k, out in outs.items()}
    print(f"{len(published)} frames published at {args.fps:g} Hz (shared 2-core machine; bridge report: "
          f"{report.strip()})")
    p50 = {}
    for k, arr in arrivals.items():
        lat = np.array([(arr[f] - published[f]) / 1e6 for f in published if f in arr])
        p50[k] = float(np.percentile(lat, 50)) if lat.size else float("nan")
        print(f"  {k:7s} received {lat.size / max(1, len(published)) * 100:6.2f} %   published -> received "
              f"p50 {p50[k]:.3f} ms  p99 {np.percentile(lat, 99) if lat.size else float('nan'):.3f} ms")
    for k in ("natnet", "lsl"):
        print(f"  {k} adds {p50[k] - p50['zeromq']:+.3f} ms p50 beyond our own publish (floor: the ZeroMQ "
              f"subscriber, {p50['zeromq']:.3f} ms; bar <= 0.5 ms)")
    _pack_cost(lt, rig.name)
    return 0


def _pack_cost(lt, rig_name: str) -> None:
    """The bridge's own CPU per frame (decode excluded): NatNet packing and the LSL sample, timed here
    against a floor measured in the same run (copying the frame's xyz array once)."""
    from cagecap.core import wire
    from cagecap.track.lsl_stream import LslConfig, LslOutlets
    from cagecap.track.natnet import FrameData, Scene, frame_of_data

    frames = [m for m in lt.got if isinstance(m, wire.Frame3D)][-200:]
    fds = [FrameData(frame=f.frame, ids=f.ids, xyz_mm=f.xyz, residual_mm=f.residual, labels=f.labels,
                     timestamp_s=f.published_ns / 1e9, published_ns=f.published_ns) for f in frames]
    scene = Scene()
    lsl = LslOutlets(LslConfig(slots=64, source_id="bench"), scene, 100.0, rig_name + "-bench")

    def timed(fn) -> float:
        t = time.perf_counter_ns()
        for fd in fds:
            fn(fd)
        return (time.perf_counter_ns() - t) / len(fds) / 1e6

    floor = min(timed(lambda fd: fd.xyz_mm.copy()) for _ in range(5))
    nat = min(timed(lambda fd: frame_of_data(fd, scene, (4, 1))) for _ in range(5))
    lsl_ms = min(timed(lsl.push) for _ in range(5))
    k = int(np.mean([fd.ids.size for fd in fds]))
    print(f"  per-frame CPU ({k} markers): NatNet pack {nat:.3f} ms, LSL sample + push {lsl_ms:.3f} ms "
          f"(floor, one array copy: {floor:.4f} ms)")
    lsl.close()


if __name__ == "__main__":
    sys.exit(main())
