"""GET /metrics: Prometheus text built at scrape time from the aggregator's snapshot.

A custom collector on a per-app registry (no global registry, no multiprocess mode): the numbers
come from the workers' heartbeats and the tracker's frames that the server already receives.

Not here: counting -- every number is read from the aggregator and the supervisor at scrape time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

from cagecap.server.takes import disk_status
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector

if TYPE_CHECKING:
    from cagecap.server.controller import Controller

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class CagecapCollector(Collector):
    """Prometheus collector that reads the controller at each scrape (nothing is counted here)."""

    def __init__(self, controller: Callable[[], Controller]):
        self._controller = controller

    def collect(self) -> Iterator[Metric]:
        """Every metric family: cameras, 3D markers and frames, rejected messages, latency, restarts, WebSocket
        clients.
        """
        ctl = self._controller()
        rows = ctl.aggregator.camera_rows()
        up = GaugeMetricFamily("cagecap_camera_up", "1 when the camera's worker reports running", labels=["camera"])
        fps = GaugeMetricFamily("cagecap_camera_fps", "measured frame rate over the last second", labels=["camera"])
        frames = CounterMetricFamily("cagecap_camera_frames", "frames delivered by the camera", labels=["camera"])
        drops = CounterMetricFamily("cagecap_camera_dropped_frames", "dropped frames by cause",
                                    labels=["camera", "cause"])
        permille = GaugeMetricFamily("cagecap_camera_dropped_permille", "dropped frames per mille, last second",
                                     labels=["camera", "cause"])
        detect = GaugeMetricFamily("cagecap_camera_detect_ms", "detection time per frame, last second",
                                   labels=["camera", "stat"])
        blobs = GaugeMetricFamily("cagecap_camera_blobs", "mean blobs per frame, last second", labels=["camera"])
        age = GaugeMetricFamily("cagecap_camera_last_frame_age_seconds", "time since the camera's last frame",
                                labels=["camera"])
        temp = GaugeMetricFamily("cagecap_camera_temperature_celsius", "device temperature", labels=["camera"])
        queues = GaugeMetricFamily("cagecap_worker_queue_depth", "worker queue depths", labels=["camera", "queue"])
        for r in rows:
            c = r["id"]
            up.add_metric([c], 1.0 if r["state"] == "running" else 0.0)
            fps.add_metric([c], float(r["fps"]))
            frames.add_metric([c], float(r.get("frames_total", r["frames"])))  # cumulative across worker restarts
            for cause, n in r["dropped"].items():
                drops.add_metric([c, cause], float(n))
            for cause, v in r["dropped_permille"].items():
                permille.add_metric([c, cause], float(v))
            if r["detect_ms"] is not None:
                detect.add_metric([c, "mean"], float(r["detect_ms"]))
                detect.add_metric([c, "p99"], float(r["detect_ms_p99"]))
            if r["blob_count"] is not None:
                blobs.add_metric([c], float(r["blob_count"]))
            if r["last_frame_age_s"] is not None:
                age.add_metric([c], float(r["last_frame_age_s"]))
            if r["temperature_c"] is not None:
                temp.add_metric([c], float(r["temperature_c"]))
            for q, n in r["queues"].items():
                queues.add_metric([c, q], float(n))
        yield from (up, fps, frames, drops, permille, detect, blobs, age, temp, queues)

        scene = ctl.scene_json()
        markers = GaugeMetricFamily("cagecap_tracked_markers", "3D markers in the latest tracker frame")
        markers.add_metric([], float(len(scene["markers"])) if scene else 0.0)
        yield markers
        counts = ctl.aggregator.counters()
        f3d = CounterMetricFamily("cagecap_tracker_frames", "3D frames received from the tracker")
        f3d.add_metric([], float(counts["frames3d"]))
        bad = CounterMetricFamily("cagecap_rejected_messages", "malformed or wrong-version messages dropped",
                                  labels=["reason"])
        bad.add_metric(["malformed"], float(counts["malformed"]))
        bad.add_metric(["wrong_version"], float(counts["wrong_version"]))
        yield from (f3d, bad)
        hists = ctl.aggregator.latency_snapshot()
        lat = HistogramMetricFamily("cagecap_pipeline_latency_ms", "per 3D frame, ms (wall clock): stage="
                                    "end_to_end (first blob packet sent by a worker -> 3D frame published), "
                                    "assembly (-> frame complete or deadline), processing (-> published)",
                                    labels=["stage"])
        for stage, h in hists.items():
            lat.add_metric([stage], h.buckets(), sum_value=h.total)
        yield lat
        restarts = CounterMetricFamily("cagecap_process_restarts", "restarts of supervised processes",
                                       labels=["process"])
        for p in ctl.process_status():
            restarts.add_metric([p["name"]], float(p["restarts"]))
        yield restarts
        ws = GaugeMetricFamily("cagecap_websocket_clients", "connected /ws/live clients")
        ws.add_metric([], float(ctl.ws_clients))
        yield ws
        disk = disk_status(ctl.sessions_dir)
        free = GaugeMetricFamily("cagecap_sessions_free_bytes", "free space on the sessions folder's filesystem")
        low = GaugeMetricFamily("cagecap_sessions_disk_low", "1 when free space is below the warning level")
        if disk["free_bytes"] is not None:
            free.add_metric([], float(disk["free_bytes"]))
        low.add_metric([], 1.0 if disk["warning"] else 0.0)
        yield from (free, low)


def make_registry(controller: Callable[[], Controller]) -> CollectorRegistry:
    """A registry of the app's own (not the global one) holding a :class:`CagecapCollector`."""
    reg = CollectorRegistry(auto_describe=False)
    reg.register(CagecapCollector(controller))
    return reg


def render(registry: CollectorRegistry) -> bytes:
    """The registry's metrics in the Prometheus text format (:data:`CONTENT_TYPE`)."""
    return generate_latest(registry)
