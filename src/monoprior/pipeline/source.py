"""The frame source: reads a posed sequence in order in a prefetch thread and selects frames.

For every frame it checks that the colour image can be used (the sequence's ``probe_color``: the
file header, not the pixels), offers the pose to the :class:`OnlineSelector` (poses only, so it can
run ahead of the network) and decodes only the frames whose pixels are needed: those to be
predicted, those that enter the keyframe buffer (every later tuple draws on them), and, late, an
earlier frame the selector picks to pad a short tuple (``SourceFrame.late``). Most frames of a
video are none of these and are never decoded. For the frames to be predicted it reads their GT
depth (when the run evaluates) and the outputs a killed run already wrote (``resume``).

The main loop receives :class:`SourceFrame` objects in frame order. A frame whose colour image is
unreadable comes with ``skip_reason`` (the main loop warns and records it: warnings are raised in
the main thread, in order); it is taken back from the selector, so selection is that of a sequence
without it. An earlier frame that fails to decode when it is needed late is reported in
``source_errors`` and replaced in the tuple by repeats of the others (never tried again).
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Iterator

import numpy as np

from monoprior.io.errors import InputError

from .online import OnlineSelector, Selection
from .workers import lower_this_threads_priority, torch_threads


@dataclass
class SourceFrame:
    index: int
    record: object  # monoprior.io.sequence.FrameRecord
    image: np.ndarray | None = None  # uint8 HxWx3; None: not decoded (not needed) or skipped
    skip_reason: str | None = None  # set: the frame is skipped (its colour image is unusable)
    selection: Selection | None = None
    prepared: tuple | None = None  # (image_b3hw, K_b44) at the model size (OnlineDepthEstimator.prepare)
    late: dict = field(default_factory=dict)  # {earlier index: prepared} decoded now for this frame's tuple
    source_errors: list = field(default_factory=list)  # [(earlier frame id, reason)] that failed to decode late
    gt: np.ndarray | None = None  # GT depth (metres, NaN invalid) of a frame to be predicted
    gt_error: str | None = None  # why a frame's GT depth could not be read
    resumed: tuple | None = None  # (pred_mm, prior_mm, old frames.json entry) already written
    load_s: float = 0.0  # seconds spent reading and preparing this frame (and its late sources)
    load_cpu_s: float = 0.0  # the reader thread's CPU seconds of it

    @property
    def skipped(self) -> bool:
        return self.skip_reason is not None

    @property
    def predicted(self) -> bool:
        return self.selection is not None and self.selection.sources is not None


class FrameSource:
    """Iterate :class:`SourceFrame` over ``seq`` (module docstring). ``prepare(image, K)`` gives the
    model-size tensors; ``want_gt(record)`` whether a predicted frame's GT is read; ``resume(record,
    (H, W))`` the already-written outputs or None. ``prefetch`` frames are read ahead in a thread
    (0: in the caller's thread)."""

    def __init__(self, seq, selector: OnlineSelector, prepare: Callable, want_gt: Callable | None = None,
                 resume: Callable | None = None, prefetch: int = 4):
        self.seq = seq
        self.selector = selector
        self.prepare = prepare
        self.want_gt = want_gt or (lambda rec: False)
        self.resume = resume
        self.prefetch = prefetch
        self.decoded = 0  # colour images decoded so far
        self._held: set[int] = set()  # frames whose pixels the consumer (the estimator) holds
        self._bad: dict[int, str] = {}  # earlier frames that failed to decode late, and why

    def _decode(self, rec) -> np.ndarray:
        image = self.seq.load_color(rec)
        self.decoded += 1
        if image.ndim != 3 or image.shape[2] != 3:
            raise InputError(rec.color_path, f"colour image has shape {image.shape}")
        return image

    def read(self, index: int) -> SourceFrame:
        """One frame (called in order: selection is stateful)."""
        rec = self.seq.records[index]
        t0, c0 = time.perf_counter(), time.thread_time()
        f = SourceFrame(index, rec)
        probe = getattr(self.seq, "probe_color", None)
        try:
            image = self._decode(rec) if probe is None else probe(rec)
        except InputError as e:
            f.skip_reason = str(e)
            return f
        state = self.selector.snapshot() if image is None else None
        sel = self.selector.select(index, rec.world_T_cam)
        if image is None and (sel.sources is not None or sel.buffered):
            try:
                image = self._decode(rec)
            except InputError as e:  # a good header over bad pixels: as if the frame had not come
                self.selector.restore(state)
                f.skip_reason = str(e)
                return f
        self._held &= sel.keep
        f.selection = sel
        if image is not None:
            f.image = image
            f.prepared = self.prepare(image, rec.K_color)
            self._held.add(index)
        if f.predicted:
            if self.want_gt(rec):
                try:
                    f.gt = self.seq.load_depth(rec)
                except InputError as e:
                    f.gt_error = str(e)
            if self.resume is not None:
                f.resumed = self.resume(rec, image.shape[:2])
            if f.resumed is None:
                self._late_sources(f)
        f.load_s, f.load_cpu_s = time.perf_counter() - t0, time.thread_time() - c0
        return f

    def _late_sources(self, f: SourceFrame) -> None:
        """Decode the sources of ``f``'s tuple that were added without pixels (module docstring)."""
        for j in dict.fromkeys(f.selection.sources):
            if j in self._held or j in self._bad:
                continue
            rec = self.seq.records[j]
            try:
                f.late[j] = self.prepare(self._decode(rec), rec.K_color)
                self._held.add(j)
            except InputError as e:
                self._bad[j] = str(e)
                f.source_errors.append((rec.frame_id, str(e)))
        srcs = f.selection.sources
        if any(j in self._bad for j in srcs):
            good = [j for j in srcs if j not in self._bad]
            filled = [good[k % len(good)] for k in range(len(srcs))] if good else None
            f.selection = replace(f.selection, sources=filled)

    def __iter__(self) -> Iterator[SourceFrame]:
        n = len(self.seq)
        if self.prefetch <= 0:
            for i in range(n):
                with torch_threads(1):  # the same arithmetic as the thread's
                    f = self.read(i)
                yield f
            return
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()

        def produce():
            lower_this_threads_priority()
            import torch

            torch.set_num_threads(1)
            try:
                for i in range(n):
                    if stop.is_set():
                        return
                    q.put(("frame", self.read(i)))
                q.put(("end", None))
            except BaseException as e:  # noqa: BLE001 - re-raised in the consumer
                q.put(("error", e))

        t = threading.Thread(target=produce, name="monoprior-source", daemon=True)
        t.start()
        try:
            while True:
                kind, payload = q.get()
                if kind == "end":
                    return
                if kind == "error":
                    raise payload
                yield payload
        finally:
            stop.set()
            while t.is_alive():  # unblock a producer waiting on a full queue
                try:
                    q.get_nowait()
                except queue.Empty:
                    t.join(0.01)


__all__ = ["FrameSource", "SourceFrame"]
