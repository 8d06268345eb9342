"""What the HTTP and WebSocket endpoints call: one MapLocalizer held warm, a bounded queue in front of it, the
Prometheus metrics, and the map's summary for the page. No localization logic lives here: a query is
`photoloc.data.images.decode_color` (read_color's rules) then `MapLocalizer.localize`.

Poses are camera-to-world, metres, quaternions w-first (LocalizeResult.to_dict).
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest, multiprocess

from photoloc.data.images import decode_color
from photoloc.errors import ConfigError, DataError

__all__ = ["Busy", "LocalizationService", "ServiceLimits", "Metrics", "MIN_SIDE", "MULTIPROC_ENV"]

#: solve(image HxWx3 uint8, K 3x3 or None, timestamp s or None) -> a JSON-able answer with "pose" etc.
Solver = Callable[[np.ndarray, "np.ndarray | None", "float | None"], dict]
#: Smallest accepted image side (px): the network's smallest input, and below it SIFT finds nothing.
MIN_SIDE = 32
MAX_QUEUE = 1024
#: set (to a folder) for `--workers N`: prometheus_client's multiprocess mode, /metrics sums all workers
MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
_LATENCY_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 2.0, 5.0, 10.0)


class Busy(Exception):
    """More queries are waiting than ServiceLimits.max_queue: the caller answers 503 (retry later)."""


@dataclass(frozen=True)
class ServiceLimits:
    """max_body_bytes: largest upload (HTTP body or WebSocket frame); max_pixels: largest decoded image
    (width x height, refused from the header, before decoding); max_queue: queries allowed to wait for the
    localizer (more -> 503); map_points: 3D points sent by GET /map (a deterministic subsample)."""

    max_body_bytes: int = 16 * 1024 * 1024
    max_pixels: int = 25_000_000
    max_queue: int = 32
    map_points: int = 20_000

    def __post_init__(self) -> None:
        for name in ("max_body_bytes", "max_pixels", "max_queue", "map_points"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"serve.{name}: must be a positive integer, got {value!r}")
        if self.max_queue > MAX_QUEUE:
            raise ConfigError(f"serve.max_queue: at most {MAX_QUEUE}, got {self.max_queue}")


class Metrics:
    """The service's Prometheus metrics in their own registry (several apps in one process do not collide).

    Under `--workers N` ($PROMETHEUS_MULTIPROC_DIR set by photoloc.serve.server before the workers start) each
    worker writes its values to files in that folder and `exposition()` sums the counters and histograms of
    all workers, and the gauges of the live ones: a Prometheus scrape reaches one worker, and still sees the
    whole service, so rate() does not jump between workers' counters."""

    def __init__(self) -> None:
        self.multiprocess = bool(os.environ.get(MULTIPROC_ENV))
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("photoloc_requests", "HTTP requests by endpoint and status", ["endpoint", "status"],
                                registry=r)
        self.latency = Histogram("photoloc_localize_seconds", "time of one localization (decode + queue + "
                                 "localizer), seconds", ["source"], buckets=_LATENCY_BUCKETS, registry=r)
        self.stages = Counter("photoloc_poses", "answers by stage (photoloc.maploc.STAGES)", ["stage"], registry=r)
        self.rejected = Counter("photoloc_rejected", "queries refused before localization, by reason",
                                ["reason"], registry=r)
        self.frames = Counter("photoloc_track_frames", "WebSocket /track frames received", registry=r)
        self.dropped = Counter("photoloc_track_frames_dropped", "/track frames dropped because one was in work",
                               registry=r)
        self.in_flight = Gauge("photoloc_in_flight", "localizations running or waiting", registry=r,
                               multiprocess_mode="livesum")
        self.states = Counter("photoloc_track_states", "/track answers by tracker state "
                              "(photoloc.maploc.tracker.STATES)", ["state"], registry=r)
        self.sessions = Gauge("photoloc_track_sessions", "open /track WebSockets", registry=r,
                              multiprocess_mode="livesum")

    def exposition(self) -> bytes:
        """The Prometheus text of this process, or of all workers (multiprocess mode)."""
        if not self.multiprocess:
            return generate_latest(self.registry)
        everyone = CollectorRegistry()
        multiprocess.MultiProcessCollector(everyone)
        return generate_latest(everyone)

    def close(self) -> None:
        """At a worker's exit: its live gauges (in flight, sessions) leave the sum."""
        if self.multiprocess:
            multiprocess.mark_process_dead(os.getpid())


def _intrinsics(fx: float | None, fy: float | None, cx: float | None, cy: float | None) -> np.ndarray | None:
    """fx, fy, cx, cy (all or none) -> 3x3 K or None; DataError for a partial or non-finite set."""
    values = (fx, fy, cx, cy)
    if all(v is None for v in values):
        return None
    if any(v is None for v in values):
        raise DataError("intrinsics: give all of fx, fy, cx, cy (pixels at the image's size) or none")
    if not all(math.isfinite(v) for v in values) or fx <= 0 or fy <= 0:
        raise DataError(f"intrinsics: must be finite with positive focal lengths, got {list(values)}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


class LocalizationService:
    """One warm MapLocalizer in one worker thread (one query at a time per process, in arrival order: the
    localizer uses every torch/OpenCV thread it has) and a bounded wait (ServiceLimits.max_queue).

    `await localize(data, ...)` -> the JSON-able answer: LocalizeResult.to_dict() plus "id", "timestamp",
    "width", "height" and "service_ms" (ms): "queue" (waiting for the worker thread, the hand-off included),
    "decode", "localize" (the library call, LocalizeResult.to_dict included), "back" (the hand-back to the event
    loop), "total" (all of it). DataError for a bad image or
    intrinsics, Busy when the queue is full. `map_summary()` -> what GET /map sends."""

    def __init__(self, map_path: str | os.PathLike, checkpoint: str | os.PathLike | None = None,
                 limits: ServiceLimits = ServiceLimits(), localizer_config: Any = None,
                 trust_intrinsics: bool = False):
        from photoloc.maploc.localizer import LocalizerConfig, MapLocalizer

        self.limits = limits
        self.map_path = Path(map_path)
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        if localizer_config is None:
            localizer_config = LocalizerConfig(prior_k=3 if checkpoint is not None else 0,
                                               trust_intrinsics=trust_intrinsics)
        self.localizer = MapLocalizer(self.map_path, self.checkpoint, localizer_config)
        self.metrics = Metrics()
        self.started = time.time()
        self._ids = itertools.count(1)
        self._waiting = 0
        # every query runs in this one thread, in arrival order: the localizer (torch, OpenCV, a tracker's state)
        # is not shared between threads, and its per-thread buffers are allocated once, not once per thread
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="photoloc-localize")
        self._summary: dict[str, Any] | None = None
        self.listeners: set[asyncio.Queue] = set()  # the live page's /events subscribers

    # --- queries -----------------------------------------------------------------------------------
    def decode(self, data: bytes, name: str) -> np.ndarray:
        """Encoded JPEG/PNG -> HxWx3 uint8 (decode_color), refusing images under MIN_SIDE px a side."""
        image = decode_color(data, name, max_pixels=self.limits.max_pixels)
        h, w = image.shape[:2]
        if min(h, w) < MIN_SIDE:
            raise DataError(f"image is {w}x{h} pixels; the localizer needs at least {MIN_SIDE}x{MIN_SIDE}", name)
        return image

    def _work(self, data: bytes, name: str, solve: Solver | None, K: np.ndarray | None, timestamp: float | None
              ) -> tuple[dict[str, Any], np.ndarray, list[float]]:
        """In the service's one thread (so the localizer is never shared): decode, then the localizer (or `solve`).
        -> (answer, image, [t_started, t_decoded, t_done] perf_counter times)."""
        t0 = time.perf_counter()
        image = self.decode(data, name)
        t1 = time.perf_counter()
        result = self.localizer.localize(image, K).to_dict() if solve is None else solve(image, K, timestamp)
        return result, image, [t0, t1, time.perf_counter()]

    def tracker(self) -> Any:
        """A photoloc.maploc.tracker.Tracker on this service's localizer (one per /track session)."""
        from photoloc.maploc.tracker import Tracker

        return Tracker(self.localizer)

    async def localize(self, data: bytes, name: str = "upload", fx: float | None = None, fy: float | None = None,
                       cx: float | None = None, cy: float | None = None, timestamp: float | None = None,
                       source: str = "http", solve: Solver | None = None) -> dict[str, Any]:
        """See the class docstring. `solve(image, K, timestamp) -> dict` replaces MapLocalizer.localize (the
        /track session's tracker); it runs in the same thread and queue."""
        t0 = time.perf_counter()
        if self._waiting >= self.limits.max_queue:
            self.metrics.rejected.labels("busy").inc()
            raise Busy(f"{self._waiting} queries are waiting (limit {self.limits.max_queue}); retry later")
        self._waiting += 1
        self.metrics.in_flight.inc()
        try:
            K = _intrinsics(fx, fy, cx, cy)
            if timestamp is not None and not math.isfinite(timestamp):
                raise DataError(f"timestamp: must be a finite number of seconds, got {timestamp}")
            result, image, (t1, t2, t3) = await asyncio.get_running_loop().run_in_executor(
                self._executor, self._work, data, name, solve, K, timestamp)
            t4 = time.perf_counter()
        except DataError:
            self.metrics.rejected.labels("bad_input").inc()
            raise
        finally:
            self._waiting -= 1
            self.metrics.in_flight.dec()
        ms = {"queue": t1 - t0, "decode": t2 - t1, "localize": t3 - t2, "back": t4 - t3, "total": t4 - t0}
        result.update(id=next(self._ids), timestamp=result.get("timestamp", timestamp), width=int(image.shape[1]),
                      height=int(image.shape[0]),
                      source=source, service_ms={k: round(1000 * v, 2) for k, v in ms.items()})
        self.metrics.latency.labels(source).observe(t4 - t0)
        if "stage" in result:
            self.metrics.stages.labels(result["stage"]).inc()
        if "state" in result:
            self.metrics.states.labels(result["state"]).inc()
        self.publish(result)
        return result

    # --- the live page -----------------------------------------------------------------------------
    def publish(self, result: dict[str, Any]) -> None:
        """Send an answer to every /events subscriber; a subscriber whose queue is full misses it (bounded)."""
        for queue in list(self.listeners):
            if queue.full():
                continue
            queue.put_nowait(result)

    def map_summary(self) -> dict[str, Any]:
        """GET /map: keyframe positions and quaternions (w-first, camera-to-world), a deterministic subsample of
        the map's 3D points (metres) with their colours (0-255 RGB from the decoded keyframe images), the bounds, and
        the map's camera (size, K). Computed once."""
        if self._summary is not None:
            return self._summary
        self._summary = self.localizer.map.overview(self.limits.map_points)
        return self._summary

    def health(self) -> dict[str, Any]:
        m = self.localizer.map
        return {"status": "ok", "map": str(self.map_path), "keyframes": len(m),
                "checkpoint": str(self.checkpoint) if self.checkpoint else None,
                "uptime_s": round(time.time() - self.started, 1), "waiting": self._waiting, "pid": os.getpid()}
