"""The SLAM back end live: :class:`SlamWorker`, one thread that owns a :class:`SlamBackend`.

Why a thread of its own (not the map worker, not the loop): a loop search (ICP and the correlative
search against a submap) costs tens of ms, a solve up to ``[slam] optimize_max_seconds``, the grid
rebuild at a save more; on the loop any of them would break the loop-stall budget, and on the map
worker they would delay the integration the live view shows. On the loop each registered scan costs
one append to a bounded queue (:meth:`SlamWorker.submit`).

Latest wins: the queue holds at most ``[slam] queue_depth`` scans; when the worker falls behind the
oldest waiting scan is skipped (counted in ``skipped``). A skipped scan only means the graph has one
scan fewer to choose a node from: the session keeps every pose, and a save corrects them all by the
graph (:meth:`algos.loops.LoopCloser.correct`). Jobs (a save's snapshot, a new session's reset) go
through the same queue, in order after the scans submitted before them, and are never skipped.

Everything that touches the backend runs on the worker thread, so it needs no lock; the loop reads
only :meth:`status` (a copy the worker refreshes after each node and job) and the counters.
``after_node(backend)`` runs there too after every scan that became a node: the mapping session
asks it for the live grid rebuilt after a solve (:meth:`SlamBackend.live_map`) and hands that to
the loop itself.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import threading
import time
from typing import Any, Callable, Deque, Dict, Optional

from runtime.messages import RegisteredScan
from runtime.tasks.mapping.slam import SlamBackend

log = logging.getLogger("scout.slam")


class _Job:
    __slots__ = ("fn", "future")

    def __init__(self, fn: Callable[[SlamBackend], Any]) -> None:
        self.fn = fn
        self.future: "concurrent.futures.Future[Any]" = concurrent.futures.Future()


class SlamWorker:
    """A bounded, latest-wins queue of registered scans in front of a back end on its own thread."""

    def __init__(self, make_backend: Callable[[], SlamBackend], depth: int, name: str = "scout-slam",
                 after_node: Optional[Callable[[SlamBackend], None]] = None) -> None:
        self._make = make_backend
        self.after_node = after_node
        self.backend = make_backend()
        self.depth = max(1, int(depth))
        self.name = name
        self._q: Deque[Any] = collections.deque()
        self._scans = 0  # scans (not jobs) in the queue
        self._cond = threading.Condition()
        self._busy = False
        self._closed = False
        self._thread: Optional[threading.Thread] = None
        self.counters: Dict[str, int] = {"submitted": 0, "processed": 0, "skipped": 0, "errors": 0, "max_depth": 0}
        self.add_s_max = 0.0
        self.last_error = ""
        self._status: Dict[str, Any] = self.backend.status()

    # -- the loop's side (each call O(1) but for a skip behind a job) -------------------------------
    def submit(self, reg: RegisteredScan) -> None:
        """Queue one registered scan; skip the oldest waiting one when the queue is full."""
        with self._cond:
            if self._closed:
                return
            if self._scans >= self.depth:
                for i, item in enumerate(self._q):
                    if not isinstance(item, _Job):
                        del self._q[i]
                        break
                self._scans -= 1
                self.counters["skipped"] += 1
            self._q.append(reg)
            self._scans += 1
            self.counters["submitted"] += 1
            self.counters["max_depth"] = max(self.counters["max_depth"], self._scans)
            self._cond.notify()
        self._start()

    def call(self, fn: Callable[[SlamBackend], Any]) -> "concurrent.futures.Future[Any]":
        """Run ``fn(backend)`` on the worker after every scan submitted so far; its future (await it
        on the loop with ``asyncio.wrap_future``)."""
        job = _Job(fn)
        with self._cond:
            if self._closed:
                job.future.set_exception(RuntimeError("the SLAM worker is closed"))
                return job.future
            self._q.append(job)
            self._cond.notify()
        self._start()
        return job.future

    def reset(self) -> "concurrent.futures.Future[Any]":
        """A fresh back end (a new mapping session: a new graph), after the scans queued so far."""
        return self.call(self._replace)

    def idle(self) -> bool:
        """Nothing queued and nothing running (replay's idle check)."""
        with self._cond:
            return not self._q and not self._busy

    def close(self) -> None:
        """Stop the thread after what it is doing (queued jobs fail, queued scans are dropped);
        does not wait for it, so it never blocks the loop."""
        with self._cond:
            self._closed = True
            for item in self._q:
                if isinstance(item, _Job) and not item.future.done():
                    item.future.set_exception(RuntimeError("the SLAM worker is closed"))
            self._q.clear()
            self._scans = 0
            self._cond.notify_all()

    def status(self) -> Dict[str, Any]:
        """The back end's status (as of its last node or job) with the worker's queue counters."""
        with self._cond:
            out = dict(self._status)
            out["worker"] = dict(self.counters, waiting=self._scans, add_ms_max=round(self.add_s_max * 1e3, 2),
                                 last_error=self.last_error)
        return out

    # -- the worker thread ------------------------------------------------------------------------
    def _start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()

    def _replace(self, backend: SlamBackend) -> None:
        self.backend = self._make()

    def _next(self) -> Any:
        with self._cond:
            self._busy = False
            while not self._q and not self._closed:
                self._cond.wait()
            if self._closed:
                return None
            item = self._q.popleft()
            if not isinstance(item, _Job):
                self._scans -= 1
            self._busy = True
            return item

    def _run(self) -> None:
        while True:
            item = self._next()
            if item is None:
                return
            if isinstance(item, _Job):
                self._run_job(item)
            else:
                self._add(item)

    def _add(self, reg: RegisteredScan) -> None:
        t0 = time.perf_counter()
        try:
            node = self.backend.add(reg)
            if node and self.after_node is not None:
                self.after_node(self.backend)
        except Exception as e:  # noqa: BLE001 - a bad scan must not end the back end; said in status
            node = False
            self._error(e)
        dt = time.perf_counter() - t0
        status = self.backend.status() if node else None
        with self._cond:
            self.counters["processed"] += 1
            self.add_s_max = max(self.add_s_max, dt)
            if status is not None:
                self._status = status

    def _run_job(self, job: _Job) -> None:
        try:
            result = job.fn(self.backend)
        except BaseException as e:  # noqa: BLE001 - handed to the caller through the future
            job.future.set_exception(e)
        else:
            job.future.set_result(result)
        status = self.backend.status()
        with self._cond:
            self._status = status

    def _error(self, e: Exception) -> None:
        with self._cond:
            self.counters["errors"] += 1
            self.last_error = f"{type(e).__name__}: {e}"
        log.error("the SLAM back end failed on a scan: %s: %s", type(e).__name__, e)


__all__ = ["SlamWorker"]
