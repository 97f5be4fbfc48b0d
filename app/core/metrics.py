"""Prometheus metrics, one registry per app so several apps can live in one process."""

from __future__ import annotations

import contextlib

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info

_LATENCY_BUCKETS_S = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0)
#: Fine around people (1.5-2 m), coarse for cars, vans and trucks.
_HEIGHT_BUCKETS_M = (
    0.25, 0.5, 0.75, 1.0, 1.2, 1.4, 1.5, 1.6, 1.7, 1.8, 1.9, 2.0, 2.25, 2.5, 3.0, 3.5, 4.0, 5.0,
)


class Metrics:
    """Every series the service exports on GET /metrics."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "mohe_requests", "HTTP requests by route template, method and status",
            ["route", "method", "status"], registry=r,
        )
        self.request_seconds = Histogram(
            "mohe_request_duration_seconds", "HTTP request latency by route template",
            ["route"], buckets=_LATENCY_BUCKETS_S, registry=r,
        )
        self.stage_seconds = Histogram(
            "mohe_stage_duration_seconds",
            "Pipeline stage latency (decode, preprocess, inference, postprocess, geometry, total)",
            ["stage"], buckets=_LATENCY_BUCKETS_S, registry=r,
        )
        self.inference_seconds = Histogram(
            "mohe_detector_inference_seconds", "ONNX session run time per frame",
            ["model"], buckets=_LATENCY_BUCKETS_S, registry=r,
        )
        self.frames = Counter(
            "mohe_frames_processed", "Frames measured per camera", ["camera"], registry=r,
        )
        self.session_runs = Counter(
            "mohe_detector_runs",
            "Detector session runs of a frame: alone (all threads) or shared (another "
            "frame's run at the same time, on the fewer-threads session)",
            ["lane"], registry=r,
        )
        self.dropped = Counter(
            "mohe_frames_dropped", "Stream frames replaced by a newer one (latest frame wins)",
            ["camera"], registry=r,
        )
        self.objects = Counter(
            "mohe_objects_measured", "Objects with a height, per camera and class",
            ["camera", "label"], registry=r,
        )
        self.frame_seconds = Histogram(
            "mohe_frame_duration_seconds", "Pipeline time per measured frame (decode to geometry)",
            ["camera"], buckets=_LATENCY_BUCKETS_S, registry=r,
        )
        self.object_height = Histogram(
            "mohe_object_height_meters", "Measured object heights per camera and class",
            ["camera", "label"], buckets=_HEIGHT_BUCKETS_M, registry=r,
        )
        self.failures = Counter(
            "mohe_inference_failures", "Frames whose detector run failed", ["camera"], registry=r,
        )
        self.active_streams = Gauge(
            "mohe_active_streams", "Open /stream WebSocket connections", registry=r,
        )
        self.camera_up = Gauge(
            "mohe_camera_up", "1 when the camera's profile loaded, 0 when it is in error",
            ["camera"], registry=r,
        )
        self.limit_refusals = Counter(
            "mohe_limit_refusals",
            "Connections, requests, messages or frames refused or closed by a limit",
            ["limit"], registry=r,
        )
        self.model_info = Info("mohe_model", "Detector models loaded", ["model"], registry=r)

    def forget(self, camera: str) -> None:
        """Drop every series of a removed camera: /metrics lists it no more, and the
        process holds nothing of it (a camera id is a label value chosen by a client)."""
        for metric in (self.frames, self.dropped, self.frame_seconds, self.failures,
                       self.camera_up):
            with contextlib.suppress(KeyError):
                metric.remove(camera)
        for per_class in (self.objects, self.object_height):
            labels = {sample.labels["label"] for family in per_class.collect()
                      for sample in family.samples if sample.labels.get("camera") == camera}
            for label in labels:
                with contextlib.suppress(KeyError):
                    per_class.remove(camera, label)
