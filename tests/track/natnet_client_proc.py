"""Run as a process: the `natnet` PyPI client connects to a NatNet server, asks for the model
definitions, records frames until none came for a while (or for at most MAX seconds), and prints
them as JSON lines.  Usage: natnet_client_proc.py CMD_PORT DATA_PORT unicast|multicast QUIET_S [MAX_S]"""

from __future__ import annotations

import json
import sys
import time

import natnet


def main() -> int:
    import faulthandler
    import os
    if os.environ.get("NATNET_PROC_DUMP"):
        faulthandler.dump_traceback_later(float(os.environ["NATNET_PROC_DUMP"]), exit=False)
    cmd_port, data_port, mode, quiet_s = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], float(sys.argv[4])
    max_s = float(sys.argv[5]) if len(sys.argv) > 5 else float("inf")  # a live stream never goes quiet
    frames, descs = [], []
    client = natnet.NatNetClient(server_ip_address="127.0.0.1", local_ip_address="127.0.0.1", command_port=cmd_port,
                                 data_port=data_port, use_multicast=mode == "multicast")
    client.on_data_frame_received_event.handlers.append(lambda f: frames.append((time.time_ns(), f)))
    client.on_data_description_received_event.handlers.append(descs.append)
    client.connect(timeout=10)
    client.run_async()
    client.request_modeldef()
    print(json.dumps({"ready": True, "version": str(client.protocol_version)}), flush=True)
    last = t0 = time.monotonic()
    n = 0
    while time.monotonic() - last < quiet_s and time.monotonic() - t0 < max_s:
        time.sleep(0.05)
        if len(frames) != n:
            n, last = len(frames), time.monotonic()
    client.shutdown()
    for d in descs:
        print(json.dumps({"kind": "modeldef", "marker_sets": [[m.name, list(m.marker_names)] for m in d.marker_sets],
                          "rigid_bodies": [[r.name, r.id_num, [list(m.pos) for m in r.markers],
                                            [m.name for m in r.markers]] for r in d.rigid_bodies],
                          "skeletons": [[s.name, s.id_num, [[b.name, b.id_num, b.parent_id]
                                                            for b in s.rigid_body_descriptions]]
                                        for s in d.skeletons]}))
    for t_ns, f in frames:
        print(json.dumps({"kind": "frame", "t_ns": t_ns, "frame": f.prefix.frame_number,
                          "labeled": [[m.id_num, list(m.pos), m.param, m.residual] for m in f.labeled_markers],
                          "unlabeled": [list(p) for p in f.unlabeled_marker_pos],
                          "marker_sets": [[m.model_name, [list(p) for p in m.marker_pos_list]] for m in f.marker_sets],
                          "rigid_bodies": [[r.id_num, list(r.pos), list(r.rot), r.tracking_valid]
                                           for r in f.rigid_bodies],
                          "skeletons": [[s.id_num, [[b.id_num, list(b.pos)] for b in s.rigid_bodies]]
                                        for s in f.skeletons],
                          "transmit_ns": f.suffix.stamp_transmit}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
