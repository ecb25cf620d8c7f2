"""A node's inbox: what Zenoh's threads hand to the node's main thread, in arrival order.

A Zenoh callback only appends the raw sample (:class:`Sample`: key, bytes, arrival time) and
wakes the main thread if it sleeps; decoding, checking and acting happen on the main thread
(:mod:`bus.node`), so a callback holds the GIL for a few microseconds and every message costs
one thread wake-up, not two. The main thread sleeps in one ``select`` on an eventfd that
callbacks, signal handlers and other threads write to, and on any other file descriptor the
node watches (the launcher's pidfd): nothing else of a node needs a thread of its own.

Items are typed: :class:`Sample` (a message to decode), :class:`Alive` (a liveliness token
appeared or vanished). A stop request is no item: it is the node's flag, and
:meth:`Inbox.wake` makes a sleeping :meth:`Inbox.get` return so the flag is seen at once.
"""

from __future__ import annotations

import os
import select
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class Sample:
    """A sample as Zenoh delivered it; ``route`` is what the subscription decodes it with."""

    key: str
    data: bytes
    arrived_ns: int  # time.monotonic_ns() in the callback
    route: Any = None


@dataclass(frozen=True, slots=True)
class Alive:
    """The liveliness token of node ``who`` appeared (``up``) or vanished."""

    who: str
    up: bool


Item = Sample | Alive


class Inbox:
    """A deque that Zenoh's threads append to and the main thread takes from, waking it
    through an eventfd only while it sleeps; ``bytes`` counts the sample bytes waiting."""

    def __init__(self) -> None:
        self._q: deque[Item] = deque()
        self._fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        self._sleeping = False
        self._watched: dict[int, Callable[[], None]] = {}
        self._lock = threading.Lock()  # for ``bytes``: callbacks may run on several threads
        self.bytes = 0

    def put(self, item: Item) -> None:
        """Any thread: queue ``item``, wake the main thread if it sleeps."""
        if isinstance(item, Sample):
            with self._lock:
                self.bytes += len(item.data)
        self._q.append(item)
        if self._sleeping:
            self._signal()

    def on_sample(self, route: Any = None) -> Callable[[Any], None]:
        """A Zenoh subscriber callback that queues each sample raw, with ``route``."""
        put, now, cls = self.put, time.monotonic_ns, Sample

        def callback(sample: Any) -> None:
            put(cls(str(sample.key_expr), sample.payload.to_bytes(), now(), route))

        return callback

    def wake(self) -> None:
        """Any thread or a signal handler: make a sleeping :meth:`get` return now."""
        self._signal()

    def _signal(self) -> None:
        try:
            os.eventfd_write(self._fd, 1)
        except OSError:  # closed at the end of the node, or the counter is full: awake
            pass

    def watch_fd(self, fd: int, on_ready: Callable[[], None]) -> None:
        """Call ``on_ready`` (on the main thread) when ``fd`` becomes readable, once."""
        self._watched[fd] = on_ready

    def get(self, timeout: float | None) -> Item | None:
        """The next item, or None once ``timeout`` seconds passed (None: no limit) or the inbox
        was woken without an item (a stop request, a watched fd)."""
        if not self._q:
            self.wait(timeout)
        return self._pop() if self._q else None

    def wait(self, timeout: float | None) -> None:
        """Sleep until an item is queued, the inbox is woken or ``timeout`` passed; takes
        nothing."""
        q = self._q
        if q:
            return
        self._sleeping = True
        try:
            if q:  # appended between the check above and the flag: no wake-up was sent
                return
            ready = select.select([self._fd, *self._watched], [], [], timeout)[0]
        finally:
            self._sleeping = False
        for fd in ready:
            if fd == self._fd:
                try:
                    os.eventfd_read(self._fd)
                except BlockingIOError:
                    pass
            else:
                self._watched.pop(fd)()

    def _pop(self) -> Item:
        item = self._q.popleft()
        if isinstance(item, Sample):
            with self._lock:
                self.bytes -= len(item.data)
        return item

    def __len__(self) -> int:
        return len(self._q)

    def close(self) -> None:
        fd, self._fd = self._fd, -1
        if fd >= 0:
            os.close(fd)
