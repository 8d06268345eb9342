"""WebSocket /track: a stream of frames -> one pose message per processed frame, with backpressure.

Protocol (client -> server): a binary message is one JPEG/PNG frame; a text message is JSON settings for
the frames after it: {"fx", "fy", "cx", "cy"} (the camera, px; null to go back to the map's camera) and/or
{"timestamp": s} for the next frame. Server -> client, JSON text:

    {"type": "pose", "frame": n, ...the /localize answer..., "received": r, "dropped": d}   per processed frame
    {"type": "error", "frame": n, "detail": reason}                                         a frame refused (4xx)

Frame numbers count the binary messages received (1, 2, ...). Backpressure: while a frame is in work, the
frames that arrive are dropped and counted (`dropped`, and photoloc_track_frames_dropped in /metrics), never
queued; so a client that sends faster than the localizer answers gets the freshest frames answered.

Modes (query parameter `mode`): "track" (default) runs one photoloc.maploc.tracker.Tracker per connection
over the frames it processes, in order (answers carry "state" tracking / relocalized / lost, "method",
confidence); "localize" answers each frame on its own with MapLocalizer (answers carry "stage"), as
POST /localize does. A dropped frame is never seen by the tracker: it predicts across the gap (timestamps,
when given, scale its motion model).
"""

from __future__ import annotations

import asyncio
import json
import math
from typing import Any

from fastapi import WebSocket, WebSocketDisconnect

from photoloc.errors import DataError
from photoloc.serve.service import Busy, LocalizationService

__all__ = ["FrameSession"]


class FrameSession:
    """One /track connection: a receive loop, at most one frame in work, counters."""

    def __init__(self, service: LocalizationService, ws: WebSocket, mode: str = "track"):
        self.service, self.ws, self.mode = service, ws, mode
        self._tracker = service.tracker() if mode == "track" else None
        self.received = self.dropped = self.answered = 0
        self.camera: dict[str, float | None] = {"fx": None, "fy": None, "cx": None, "cy": None}
        self.timestamp: float | None = None
        self._work: asyncio.Task | None = None
        self._send = asyncio.Lock()

    async def pose(self, data: bytes, frame: int, timestamp: float | None) -> dict[str, Any]:
        """One frame -> the answer: the session's tracker, or per-frame localization (mode "localize")."""
        solve = None
        if self._tracker is not None:
            tracker = self._tracker

            def solve(image, K, ts):
                return tracker.track(image, ts, K).to_dict()
        return await self.service.localize(data, f"frame {frame}", timestamp=timestamp, source="track",
                                           solve=solve, **self.camera)

    async def _answer(self, data: bytes, frame: int, timestamp: float | None) -> None:
        try:
            result = await self.pose(data, frame, timestamp)
            message = {"type": "pose", "frame": frame, **result, "received": self.received, "dropped": self.dropped}
            self.answered += 1
        except (DataError, Busy) as exc:
            message = {"type": "error", "frame": frame, "detail": str(exc)}
        await self._send_json(message)

    async def _send_json(self, message: dict[str, Any]) -> None:
        async with self._send:
            try:
                await self.ws.send_text(json.dumps(message))
            except (WebSocketDisconnect, RuntimeError):  # the client went while we answered
                pass

    def _settings(self, text: str) -> str | None:
        """Apply a text message; the reason when it is not valid settings."""
        try:
            settings = json.loads(text)
        except json.JSONDecodeError as exc:
            return f"text message is not JSON ({exc.msg})"
        if not isinstance(settings, dict) or not set(settings) <= {"fx", "fy", "cx", "cy", "timestamp"}:
            return "text message must be a JSON object with keys among fx, fy, cx, cy, timestamp"
        for key, value in settings.items():
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                      or not math.isfinite(value)):
                return f"{key}: must be a finite number or null, got {value!r}"
        if "timestamp" in settings:
            self.timestamp = settings.pop("timestamp")
        self.camera.update({k: (None if v is None else float(v)) for k, v in settings.items()})
        return None

    async def run(self) -> None:
        metrics = self.service.metrics
        try:
            while True:
                message = await self.ws.receive()
                if message["type"] == "websocket.disconnect":
                    break
                if message.get("text") is not None:
                    problem = self._settings(message["text"])
                    if problem:
                        await self._send_json({"type": "error", "frame": None, "detail": problem})
                    continue
                data = message.get("bytes") or b""
                self.received += 1
                metrics.frames.inc()
                if self._work is not None and not self._work.done():
                    self.dropped += 1
                    metrics.dropped.inc()
                    continue
                timestamp, self.timestamp = self.timestamp, None
                self._work = asyncio.ensure_future(self._answer(data, self.received, timestamp))
        except WebSocketDisconnect:
            pass
        finally:  # a frame in work finishes (its thread cannot be stopped); its answer has nobody to go to
            if self._work is not None:
                await asyncio.gather(self._work, return_exceptions=True)
            if self._tracker is not None:
                self._tracker.close()  # the asynchronous anchor's thread ends with its session
