"""Dynamic batching: concurrent refinements merged into one encoder run and one step batch.

Worker threads prepare their request's objects (decode, crop, render) in parallel as before;
then, instead of running the network loop themselves, they hand the prepared objects to the
:class:`DynamicBatcher`.  Its one thread takes the oldest waiting call, waits up to
``max_delay_s`` for more calls with the same loop options (iterations, trace), takes whole
calls until ``max_objects`` objects, runs the loop once on all of them and hands every call
its own results.  RefinePose, the objects of a RefinePoses call and TrackPose frames all go
through it alike.

Deadlines and cancellation stay per call: a waiting call checks its own deadline while it
waits (and leaves the queue when it passes); inside a running batch the loop's checks test
every member, a member whose check fails is answered with its error at once and its results
dropped, and the batch stops only when no member is left.

Why one thread: on a machine with few cores the network's intra-op threads already use them
all, so two loops at once only contend; batching trades that for larger products (better
GEMM efficiency) at the cost of the delay.  Whether it pays is measured, not assumed
(docs/performance.md, "Dynamic batching").
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Sequence

if TYPE_CHECKING:  # the pipeline builds its batcher: only the types come from there
    from service.pipeline import PreparedObject, RefinementResult, StageTimes

POLL_S = 0.005  # how often a waiting call checks its own deadline


@dataclass(frozen=True)
class BatchingConfig:
    """``max_objects`` 1 = no batching (each call runs its own loop)."""

    max_objects: int = 1
    max_delay_s: float = 0.002

    @property
    def enabled(self) -> bool:
        return self.max_objects > 1


@dataclass(eq=False)
class _Call:
    """One caller's share of a batch."""

    prepared: Sequence[PreparedObject]
    iterations: int
    return_trace: bool
    check: Callable[[], None]
    submitted: float = field(default_factory=time.perf_counter)
    done: threading.Event = field(default_factory=threading.Event)
    started: float = 0.0  # when its batch began (perf_counter)
    results: list[RefinementResult] | None = None
    times: StageTimes | None = None  # the batch's stage times
    error: BaseException | None = None

    @property
    def key(self) -> tuple[int, bool]:
        return self.iterations, self.return_trace

    def finish(self, error: BaseException | None = None) -> None:
        if not self.done.is_set():
            self.error = error
            self.done.set()


class DynamicBatcher:
    """Runs ``loop(prepared, iterations, return_trace, check, times)`` (the signature of
    :meth:`service.pipeline.RefinementLoop.iterate`) on merged calls, one batch at a time."""

    def __init__(self, loop: Callable[..., tuple[list[RefinementResult], StageTimes, int]], max_objects: int,
                 max_delay_s: float, observe_batch: Callable[[int, int], None] = lambda objects, calls: None) -> None:
        if max_objects < 1:
            raise ValueError("max_objects must be >= 1")
        self._loop, self.max_objects, self.max_delay_s = loop, max_objects, max_delay_s
        self._observe_batch = observe_batch
        self._pending: list[_Call] = []
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="batcher", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ the callers' side

    def iterate(self, prepared: Sequence[PreparedObject], iterations: int, return_trace: bool = False,
                check: Callable[[], None] = lambda: None,
                times: StageTimes | None = None) -> tuple[list[RefinementResult], StageTimes, int]:
        """What the loop would return for these objects alone; the batch's stage times are
        added to ``times`` and the wait for the batch to form counts as queueing."""
        call = _Call(prepared, iterations, return_trace, check)
        with self._cond:
            if self._closed:
                raise RuntimeError("the batcher is closed")
            self._pending.append(call)
            self._cond.notify_all()
        try:
            while not call.done.wait(POLL_S):
                check()  # our own deadline and cancellation while we wait
        except BaseException as exc:
            with self._cond:
                if call in self._pending:
                    self._pending.remove(call)
            call.finish(exc)  # a running batch drops our results
            raise
        if call.error is not None:
            raise call.error
        if times is None:
            times = call.times
        else:
            for stage, ms in call.times.ms.items():
                times.ms[stage] += ms
        times.ms["queue"] += 1e3 * (call.started - call.submitted)
        return call.results, times, iterations

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout=5)

    # ------------------------------------------------------------ the batcher's thread

    def _take(self) -> list[_Call] | None:
        """The next batch: the oldest call and, within its delay, later ones with the same loop
        options, whole calls up to ``max_objects`` objects.  None once closed."""
        with self._cond:
            while not self._pending:
                if self._closed:
                    return None
                self._cond.wait()
            first = self._pending[0]
            deadline = first.submitted + self.max_delay_s

            def fits() -> list[_Call]:
                batch, objects = [], 0
                for c in self._pending:
                    if c.key == first.key and (not batch or objects + len(c.prepared) <= self.max_objects):
                        batch.append(c)
                        objects += len(c.prepared)
                return batch

            while sum(len(c.prepared) for c in fits()) < self.max_objects and not self._closed:
                remaining = deadline - time.perf_counter()
                if remaining <= 0 or first not in self._pending:
                    break
                self._cond.wait(remaining)
            if first not in self._pending:  # it left (its deadline passed) while we waited
                return []
            batch = fits()
            for c in batch:
                self._pending.remove(c)
            return batch

    def _run(self) -> None:
        while True:
            batch = self._take()
            if batch is None:
                return
            if batch:
                self._run_batch(batch)

    def _run_batch(self, batch: list[_Call]) -> None:
        started = time.perf_counter()
        for c in batch:
            c.started = started
        live = [c for c in batch if not c.done.is_set()]
        if not live:
            return

        def check() -> None:
            """Every member's own check; a member that fails is answered now, and the batch
            goes on for the others (it stops when none is left)."""
            for c in live:
                if not c.done.is_set():
                    try:
                        c.check()
                    except BaseException as exc:  # noqa: BLE001 - the member's own error, re-raised in its thread
                        c.finish(exc)
            if all(c.done.is_set() for c in live):
                raise _NoMemberLeft

        prepared = [p for c in live for p in c.prepared]
        self._observe_batch(len(prepared), len(live))
        try:
            results, times, _ = self._loop(prepared, live[0].iterations, live[0].return_trace, check, None)
        except _NoMemberLeft:
            return
        except BaseException as exc:  # noqa: BLE001 - every member gets the batch's error
            for c in live:
                c.finish(exc)
            return
        start = 0
        for c in live:
            c.results, c.times = results[start:start + len(c.prepared)], times
            start += len(c.prepared)
            c.finish()


class _NoMemberLeft(Exception):
    """Every member of a running batch has been answered with its own error."""
