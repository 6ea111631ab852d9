"""The frame source: reads a posed sequence in order in a prefetch thread and selects frames.

For every frame it decodes the colour image, offers the pose to the :class:`OnlineSelector` (poses
only, so it can run ahead of the network), prepares the model-size tensors and, for the frames to
be predicted, reads their GT depth (when the run evaluates) and the outputs a killed run already
wrote (``resume``). The main loop receives :class:`SourceFrame` objects in frame order; a frame
whose colour image is unreadable comes as one with ``image=None`` and the reason (the main loop
warns and records it: warnings are raised in the main thread, in order).
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from monoprior.io.errors import InputError

from .online import OnlineSelector, Selection
from .workers import lower_this_threads_priority, torch_threads


@dataclass
class SourceFrame:
    index: int
    record: object  # monoprior.io.sequence.FrameRecord
    image: np.ndarray | None = None  # uint8 HxWx3; None: skipped (see skip_reason)
    skip_reason: str | None = None
    selection: Selection | None = None
    prepared: tuple | None = None  # (image_b3hw, K_b44) at the model size (OnlineDepthEstimator.prepare)
    gt: np.ndarray | None = None  # GT depth (metres, NaN invalid) of a frame to be predicted
    gt_error: str | None = None  # why a frame's GT depth could not be read
    resumed: tuple | None = None  # (pred_mm, prior_mm, old frames.json entry) already written
    load_s: float = 0.0  # seconds spent reading and preparing this frame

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

    def read(self, index: int) -> SourceFrame:
        """One frame, fully read (called in order: selection is stateful)."""
        rec = self.seq.records[index]
        t0 = time.perf_counter()
        f = SourceFrame(index, rec)
        try:
            image = self.seq.load_color(rec)
        except InputError as e:
            f.skip_reason = str(e)
            return f
        if image.ndim != 3 or image.shape[2] != 3:
            f.skip_reason = f"colour image has shape {image.shape}"
            return f
        f.image = image
        f.selection = self.selector.select(index, rec.world_T_cam)
        f.prepared = self.prepare(image, rec.K_color)
        if f.predicted:
            if self.want_gt(rec):
                try:
                    f.gt = self.seq.load_depth(rec)
                except InputError as e:
                    f.gt_error = str(e)
            if self.resume is not None:
                f.resumed = self.resume(rec, image.shape[:2])
        f.load_s = time.perf_counter() - t0
        return f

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
