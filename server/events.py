"""Server-sent events: a per-map broadcaster fed from the worker threads.

Scans are processed in threadpool workers; each subscriber is an asyncio.Queue owned by
the event loop that serves its stream, so a worker hands events over with
``loop.call_soon_threadsafe``. A subscriber that falls behind loses its oldest events
(the dashboard re-fetches state on the next one) rather than growing without bound.
"""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

NODE_ADDED = "node_added"
LOOP_CLOSED = "loop_closed"
GRAPH_OPTIMIZED = "graph_optimized"

QUEUE_SIZE = 256
KEEPALIVE_S = 15.0


@dataclass(frozen=True)
class Event:
    kind: str
    data: dict[str, Any]

    def encode(self) -> bytes:
        return f"event: {self.kind}\ndata: {json.dumps(self.data)}\n\n".encode()


_CLOSE = None  # sentinel: the map was deleted or the service stops


class _Subscriber:
    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.queue: asyncio.Queue[Event | None] = asyncio.Queue(QUEUE_SIZE)

    def put(self, event: Event | None) -> None:
        """Runs on the subscriber's loop."""
        if self.queue.full():
            self.queue.get_nowait()  # drop the oldest
        self.queue.put_nowait(event)


class Broadcaster:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribers: set[_Subscriber] = set()
        self._closed = False

    def publish(self, events: list[Event]) -> None:
        """Thread-safe; never blocks the worker."""
        with self._lock:
            subscribers = list(self._subscribers)
        for sub in subscribers:
            for event in events:
                try:
                    sub.loop.call_soon_threadsafe(sub.put, event)
                except RuntimeError:  # that loop is closed
                    self._discard(sub)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            subscribers = list(self._subscribers)
        for sub in subscribers:
            try:
                sub.loop.call_soon_threadsafe(sub.put, _CLOSE)
            except RuntimeError:
                pass

    async def stream(self) -> AsyncIterator[bytes]:
        """The text/event-stream of this map until it is closed or the client leaves."""
        sub = _Subscriber(asyncio.get_running_loop())
        with self._lock:
            closed = self._closed
            if not closed:
                self._subscribers.add(sub)
        try:
            yield b"retry: 3000\n: connected\n\n"
            while not closed:
                try:
                    event = await asyncio.wait_for(sub.queue.get(), KEEPALIVE_S)
                except TimeoutError:
                    yield b": keep-alive\n\n"
                    continue
                if event is None:
                    break
                yield event.encode()
        finally:
            self._discard(sub)

    def _discard(self, sub: _Subscriber) -> None:
        with self._lock:
            self._subscribers.discard(sub)

    @property
    def subscribers(self) -> int:
        with self._lock:
            return len(self._subscribers)
