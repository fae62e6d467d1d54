"""Run as a process: a pylsl inlet on cagecap's "<rig> markers" (and "rigid bodies") outlets; prints
the channel labels and every sample as JSON lines once no sample came for a while (or after MAX
seconds).  Usage: lsl_inlet_proc.py RIG QUIET_S BODIES(0|1) [MAX_S]"""

from __future__ import annotations

import json
import sys
import time

import pylsl


def main() -> int:
    name, quiet_s, want_bodies = sys.argv[1], float(sys.argv[2]), sys.argv[3] == "1"
    max_s = float(sys.argv[4]) if len(sys.argv) > 4 else float("inf")  # a live stream never goes quiet
    found = pylsl.resolve_byprop("name", f"{name} markers", 1, 15.0)
    if not found:
        print(json.dumps({"error": "no markers outlet"}), flush=True)
        return 1
    inlets = {"markers": pylsl.StreamInlet(found[0])}
    if want_bodies:
        rb = pylsl.resolve_byprop("name", f"{name} rigid bodies", 1, 15.0)
        if rb:
            inlets["bodies"] = pylsl.StreamInlet(rb[0])
    heads = {}
    for k, inlet in inlets.items():
        info = inlet.info(5.0)
        ch = info.desc().child("channels").child("channel")
        labels = []
        while not ch.empty():
            labels.append(ch.child_value("label"))
            ch = ch.next_sibling()
        heads[k] = {"labels": labels, "rate": info.nominal_srate(), "count": info.channel_count()}
        inlet.open_stream(5.0)
    print(json.dumps({"ready": True, "heads": heads}), flush=True)
    samples: dict[str, list] = {k: [] for k in inlets}
    last = t0 = time.monotonic()
    started = False
    while time.monotonic() - t0 < max_s:
        got = False
        for k, inlet in inlets.items():
            chunk, stamps = inlet.pull_chunk(timeout=0.02)
            if stamps:
                got = True
                now = time.time_ns()
                samples[k].extend([now, s] for s in chunk)
        if got:
            started, last = True, time.monotonic()
        elif time.monotonic() - last > (quiet_s if started else 30.0):
            break
    for k, rows in samples.items():
        for t_ns, s in rows:
            print(json.dumps({"kind": k, "t_ns": t_ns, "sample": [None if x != x else x for x in s]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
