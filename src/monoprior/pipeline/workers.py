"""Threads of the run: a background worker for the sinks, and the clock of each stage's time.

The network runs in the main thread on ``--threads`` torch threads. Everything after it (PNG
encoding, fusion, metrics, thumbnails, the resume record) runs in **one** background thread, in
frame order, so the outputs are exactly those of running the same calls in the main thread
(``serial=True``, the reference path). That thread

* uses one torch thread (``torch.set_num_threads`` is per thread) in both modes, so fusion and
  metrics do not depend on ``--threads``;
* runs at a lower CPU priority (``nice`` + :data:`BACKGROUND_NICE`, Linux: per thread), so it fills
  the cores' idle gaps around the network instead of taking a core the network's threads wait for;
* takes at most ``max_pending`` frames ahead (memory stays flat; when full, the main loop waits and
  that wait is counted on the critical path);
* hands its first exception to the main thread at the next ``submit`` or at ``drain``.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections import defaultdict
from contextlib import contextmanager

import torch

BACKGROUND_NICE = int(os.environ.get("MONOPRIOR_BACKGROUND_NICE", "10"))  # added to the background threads' nice value
ALLOCATOR_ENV = "MONOPRIOR_ALLOCATOR"  # "system": leave the C library's allocator as it is (tune_allocator)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_allocator_tuned: bool | None = None


def tune_allocator() -> bool:
    """Let glibc keep the memory a keyframe's tensors free for the next keyframe: blocks up to 32 MiB
    come from the heap and the heap is given back to the system only above 1 GiB free (``mallopt``
    ``M_MMAP_THRESHOLD``, ``M_TRIM_THRESHOLD``). By default glibc hands large freed blocks back at once,
    so each keyframe maps tens of MB of fresh pages again, zero-filled one by one: with this the run's
    seconds per keyframe on the 2-core machines here drop by about a tenth and its peak memory rises by
    about as much (``benchmarks/bench_allocator.py``). Once per process; nothing outside glibc, or with
    ``MONOPRIOR_ALLOCATOR=system``, or where the user set glibc's own ``MALLOC_MMAP_THRESHOLD_`` /
    ``MALLOC_TRIM_THRESHOLD_``. Returns whether the allocator is tuned."""
    global _allocator_tuned
    if _allocator_tuned is not None:
        return _allocator_tuned
    _allocator_tuned = False
    if os.environ.get(ALLOCATOR_ENV, "").lower() == "system" or any(
            k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")):
        return False
    try:
        if not os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc"):
            return False
    except (AttributeError, ValueError, OSError):  # not glibc (macOS, Windows, musl)
        return False
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _allocator_tuned = mallopt(_M_MMAP_THRESHOLD, 32 << 20) == 1 and mallopt(_M_TRIM_THRESHOLD, 1 << 30) == 1
    return _allocator_tuned


def prepare_process(threads: int | None) -> None:
    """A job's process settings: ``threads`` torch threads (None or 0: as they are) and the allocator
    (:func:`tune_allocator`). Called by ``run_job``, the adaptation and the commands' ``--threads`` (``cli.main.set_threads``)."""
    if threads:
        torch.set_num_threads(int(threads))
    tune_allocator()


class StageClock:
    """Seconds per stage: ``work`` (wall time doing it, in any thread), ``cpu`` (that thread's CPU
    time: a background stage's wall time stretches while the network holds the cores) and
    ``critical`` (main-loop wall time spent on it, waits included: the sum over stages is the loop's
    wall time). :meth:`mark` records when each computed frame left the main loop."""

    def __init__(self):
        self.work: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self.critical: dict[str, float] = defaultdict(float)
        self.marks: list[float] = []
        self._lock = threading.Lock()

    def mark(self) -> None:
        self.marks.append(time.perf_counter())

    def frame_intervals(self) -> list[float]:
        """Main-loop seconds between consecutive computed frames (the first from the loop's start)."""
        return [b - a for a, b in zip(self.marks, self.marks[1:])]

    def add_work(self, stage: str, seconds: float, cpu: float | None = None) -> None:
        with self._lock:
            self.work[stage] += seconds
            if cpu is not None:
                self.cpu[stage] += cpu

    def add_critical(self, stage: str, seconds: float) -> None:
        self.critical[stage] += seconds

    @contextmanager
    def critical_path(self, stage: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.critical[stage] += time.perf_counter() - t

    @contextmanager
    def working(self, stage: str, timings: dict | None = None):
        """Time a piece of work (any thread); also adds it to ``timings[stage]`` when given."""
        t, c = time.perf_counter(), time.thread_time()
        try:
            yield
        finally:
            dt = time.perf_counter() - t
            self.add_work(stage, dt, time.thread_time() - c)
            if timings is not None:
                timings[stage] = timings.get(stage, 0.0) + dt


def lower_this_threads_priority(increment: int = BACKGROUND_NICE) -> None:
    """Raise the calling thread's nice value (Linux: per thread; elsewhere a no-op)."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + increment))
    except (AttributeError, OSError):
        pass


@contextmanager
def torch_threads(n: int):
    """This thread's torch intra-op threads set to ``n`` for the block."""
    old = torch.get_num_threads()
    if old != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if old != n:
            torch.set_num_threads(old)


class Worker:
    """Runs submitted calls in order in one background thread (module docstring), or inline when
    ``serial``. ``clock`` gets the main loop's waits as critical time of stage ``wait_stage``."""

    _STOP = object()

    def __init__(self, name: str = "monoprior-sinks", serial: bool = False, max_pending: int = 6,
                 clock: StageClock | None = None, wait_stage: str = "sinks (waiting)"):
        self.serial = serial
        self.clock = clock or StageClock()
        self.wait_stage = wait_stage
        self._error: BaseException | None = None
        if not serial:
            self._q: queue.Queue = queue.Queue(maxsize=max_pending)
            self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
            self._thread.start()

    def _loop(self) -> None:
        lower_this_threads_priority()
        torch.set_num_threads(1)
        while True:
            item = self._q.get()
            try:
                if item is self._STOP:
                    return
                if self._error is None:
                    fn, args = item
                    with torch.no_grad():
                        fn(*args)
            except BaseException as e:  # noqa: BLE001 - handed to the main thread
                self._error = e
            finally:
                self._q.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            e, self._error = self._error, None
            raise e

    def submit(self, fn, *args) -> None:
        self._raise()
        if self.serial:
            with torch_threads(1), torch.no_grad():
                fn(*args)
            return
        with self.clock.critical_path(self.wait_stage):
            self._q.put((fn, args))

    def drain(self) -> None:
        """Wait until every submitted call has run; re-raise the first error."""
        if not self.serial:
            with self.clock.critical_path(self.wait_stage):
                self._q.join()
        self._raise()

    def close(self) -> None:
        if not self.serial and self._thread.is_alive():
            self._q.put(self._STOP)
            self._thread.join()


__all__ = ["BACKGROUND_NICE", "StageClock", "Worker", "lower_this_threads_priority", "torch_threads"]
