"""Bounded admission: at most ``workers`` requests compute at once and at most ``queue_size``
wait.  A request beyond that is refused at once (Overloaded -> RESOURCE_EXHAUSTED) instead of
queueing forever; a waiting request gives up when its deadline passes.

Admitted work runs on ``workers`` dedicated compute threads (:meth:`AdmissionController.run`),
not on the gRPC thread that carried the call: what the pipeline keeps per thread (a GL
renderer per pool, with its uploaded meshes and textures; the polish's DIS state) then exists
once per worker.  On gRPC's own threads it grew with every one of them that ever carried a
call, tens of megabytes each for large textured meshes."""

from __future__ import annotations

import contextvars
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Callable, Iterator, TypeVar

from service.errors import DeadlineExceeded, Overloaded, ShuttingDown

T = TypeVar("T")


class AdmissionController:
    def __init__(self, workers: int, queue_size: int) -> None:
        self.workers, self.queue_size = workers, queue_size
        self._slots = threading.Semaphore(workers)
        self._lock = threading.Lock()
        self._cv = threading.Condition(self._lock)
        self.active = 0
        self.waiting = 0
        self.closed = False
        # never queues: admission lets at most ``workers`` bodies call run() at once
        self._compute = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="compute")

    @contextmanager
    def admit(self, timeout_s: float | None) -> Iterator[float]:
        """Hold a worker slot for the body; yields the seconds spent waiting for it."""
        with self._lock:
            if self.closed:
                raise ShuttingDown("the server is shutting down")
            if self.active + self.waiting >= self.workers + self.queue_size:
                raise Overloaded(f"server is at capacity ({self.workers} running, {self.queue_size} queued); retry later")
            self.waiting += 1
        t0 = time.perf_counter()
        try:
            acquired = self._slots.acquire(timeout=timeout_s if timeout_s is None or timeout_s > 0 else 0)
        finally:
            with self._lock:
                self.waiting -= 1
        if not acquired:
            raise DeadlineExceeded("deadline passed while queued for a worker")
        with self._lock:
            self.active += 1
        try:
            yield time.perf_counter() - t0
        finally:
            with self._lock:
                self.active -= 1
                self._cv.notify_all()
            self._slots.release()

    def run(self, work: Callable[[], T]) -> T:
        """``work()`` on a compute thread, from inside :meth:`admit`'s body; its result or its
        exception.  The caller's context variables (the request id the logs carry) go with it."""
        return self._compute.submit(contextvars.copy_context().run, work).result()

    def close(self) -> None:
        """Refuse new work from now on (admitted requests still finish)."""
        with self._lock:
            self.closed = True

    def shutdown(self) -> None:
        """End the compute threads once the work has drained (server stop)."""
        self._compute.shutdown(wait=False, cancel_futures=True)

    def wait_idle(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self.active + self.waiting > 0:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cv.wait(remaining)
        return True


class StreamSlots:
    """At most ``limit`` TrackPose streams open at once; one more is refused (Overloaded).

    A stream holds one of the server's RPC threads for as long as it is open, idle between
    frames included, so without this bound enough open streams would take every thread and
    leave none for health checks: a liveness probe would fail under tracking load.  Frames
    still pass the AdmissionController one by one, like unary calls."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._lock = threading.Lock()
        self.open = 0

    def acquire(self) -> Callable[[], None]:
        """Take a slot; returns its release function, safe to call more than once."""
        with self._lock:
            if self.open >= self.limit:
                raise Overloaded(f"{self.open} TrackPose streams already open (--max-streams {self.limit}); "
                                 "retry later or elsewhere")
            self.open += 1
        released = threading.Event()

        def release() -> None:
            with self._lock:
                if not released.is_set():
                    released.set()
                    self.open -= 1

        return release
