"""/ws/live: the 3D scene and the camera table pushed to a browser, with limits per client.

A slow client never grows the server's memory: messages wait in a queue of ``Limits.ws_queue``
(the oldest is dropped and counted -- the newest scene is what matters) and the sender waits for
the socket to drain (uvicorn pauses on the transport's high-water mark).  The client is expected
to send nothing but small messages: one over ``ws_max_message_bytes`` closes the socket (1009),
more than the token bucket allows closes it (1008).  uvicorn's ``ws_max_size`` refuses a larger
frame before it is buffered.
"""

from __future__ import annotations

import asyncio
import json
from collections import deque
from collections.abc import Callable, Coroutine
from typing import Any

from cagecap.server.security import Limits, TokenBucket
from fastapi import WebSocket, WebSocketDisconnect

STATS_EVERY_S = 0.25  # camera table to WebSocket clients at 4 Hz; 3D frames at live_hz


async def live_loop(ws: WebSocket, controller: Any, limits: Limits, counters: dict[str, int]) -> None:
    """Send 3D frames at up to live_hz (only new ones) and the camera table at 4 Hz until the client
    goes away or breaks a limit (``counters``: dropped, closed_too_big, closed_too_fast)."""
    controller.ws_clients += 1
    period = 1.0 / max(1.0, controller.config.live_hz)
    loop = asyncio.get_running_loop()
    out: deque[str] = deque()
    ready = asyncio.Event()

    def queue(text: str) -> None:
        if len(out) >= limits.ws_queue:
            out.popleft()
            counters["dropped"] += 1
        out.append(text)
        ready.set()

    async def produce() -> None:
        last_frame: int | None = None
        next_stats = 0.0
        while True:
            now = loop.time()
            scene = controller.scene_json()
            if scene is not None and scene["frame"] != last_frame:
                last_frame = scene["frame"]
                queue(json.dumps({"type": "frame", **scene}))
            if now >= next_stats:
                next_stats = now + STATS_EVERY_S
                m = controller.machine
                queue(json.dumps({"type": "stats", "state": m.state.value,
                                  "session": m.session.name if m.session else None,
                                  "cameras": controller.cameras()}))
            await asyncio.sleep(max(0.0, period - (loop.time() - now)))

    async def deliver() -> None:
        while True:
            await ready.wait()
            ready.clear()
            while out:
                await ws.send_text(out.popleft())

    async def listen() -> None:
        bucket = TokenBucket(limits.ws_max_messages_per_s, limits.ws_burst, loop.time())
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            size = len(msg.get("text") or "") + len(msg.get("bytes") or b"")
            if size > limits.ws_max_message_bytes:
                counters["closed_too_big"] += 1
                await ws.close(code=1009, reason=f"messages are limited to {limits.ws_max_message_bytes} bytes")
                return
            if not bucket.take(loop.time()):
                counters["closed_too_fast"] += 1
                await ws.close(code=1008, reason=f"more than {limits.ws_max_messages_per_s:g} messages/s")
                return

    parts: list[Callable[[], Coroutine[Any, Any, None]]] = [produce, deliver, listen]
    tasks = [asyncio.create_task(p()) for p in parts]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            try:
                await t
            except (asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
                pass  # the browser went away, or the socket was closed above
        controller.ws_clients -= 1
