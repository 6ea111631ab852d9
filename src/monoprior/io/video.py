"""Colour frames of a video file by index, decoded lazily with PyAV (the ``phone`` extra).

:func:`video_header` reads the container header only (size, frame count, rate). :class:`VideoFrames`
decodes on demand: the first request demuxes the file once (packets only, nothing decoded) to learn
each frame's presentation time stamp and the key frames; a request then decodes forward from where
the decoder is when no key frame lies between, else seeks to the key frame at or before the frame.
Reading frames in order (a pipeline, with or without a stride) therefore decodes each frame once;
random access (training) costs at most one group of pictures. The last few decoded frames are kept.

Frame ``i`` is the ``i``-th frame in presentation order (time stamps sorted), counted from 0. The
decoder state belongs to one process (a forked DataLoader worker opens its own) and one thread at a
time (a lock). Loaders for :class:`~monoprior.io.sequence.PosedSequence`: :func:`load_video_color`,
:func:`probe_video_color` (``record.color_path`` the video, ``record.extra["video_frame"]`` the index).
"""

from __future__ import annotations

import bisect
import os
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from .errors import InputError
from .phone import need


def _open(path: Path):
    av = need("av", path)
    if not Path(path).is_file():
        raise InputError(path, "file not found" if not Path(path).exists() else "not a regular file")
    try:
        c = av.open(str(path), mode="r")
    except Exception as e:  # av.error.FFmpegError subclasses, OSError
        raise InputError(path, f"cannot open video ({type(e).__name__}: {str(e)[:120]})") from None
    if not c.streams.video:
        c.close()
        raise InputError(path, "has no video stream")
    return c


def video_header(path: str | Path) -> dict:
    """``{"width", "height", "frames" (0 when the header does not say), "fps" (None if unknown)}``."""
    path = Path(path)
    c = _open(path)
    try:
        s = c.streams.video[0]
        w, h = int(s.codec_context.width or s.width or 0), int(s.codec_context.height or s.height or 0)
        rate = s.average_rate or s.guessed_rate
        out = {"width": w, "height": h, "frames": int(s.frames or 0), "fps": float(rate) if rate else None}
    finally:
        c.close()
    if out["width"] <= 0 or out["height"] <= 0:
        raise InputError(path, f"video stream has no frame size ({out['width']}x{out['height']})")
    return out


class VideoFrames:
    """RGB uint8 frames of one video by index (module docstring)."""

    def __init__(self, path: str | Path, cache_size: int = 4):
        self.path = Path(path)
        self.cache_size = int(cache_size)
        self._lock = threading.Lock()
        self.decoded = 0  # frames decoded so far (in this process), including those skipped over
        self.seeks = 0
        self._reset()

    def _reset(self) -> None:
        self._pid = None
        self._container = None
        self._stream = None
        self._pts: list | None = None  # presentation time stamps in order; None: the file has none
        self._index: dict = {}
        self._keys: list[int] = [0]  # frame indices of key frames
        self._n = 0
        self._frames = None  # decoder iterator
        self._next: int | None = None  # index of the frame the decoder yields next
        self._cache: OrderedDict = OrderedDict()

    def __getstate__(self):
        return {"path": self.path, "cache_size": self.cache_size}

    def __setstate__(self, state):
        self.__init__(state["path"], state["cache_size"])

    def close(self) -> None:
        with self._lock:
            if self._container is not None:
                self._container.close()
            self._reset()

    # -- index ----------------------------------------------------------------------------------
    def _ensure_open(self) -> None:
        if self._container is not None and self._pid == os.getpid():
            return
        self._reset()  # a forked process must not share the parent's decoder (file offset, state)
        c = _open(self.path)
        s = c.streams.video[0]
        pts, keys = [], set()
        try:
            for pkt in c.demux(s):
                if pkt.size == 0:  # the flush packet at the end
                    continue
                pts.append(pkt.pts)
                if pkt.is_keyframe:
                    keys.add(pkt.pts)
        except Exception as e:  # a truncated file: keep the frames demuxed so far
            if not pts:
                c.close()
                raise InputError(self.path, f"cannot read video packets ({type(e).__name__}: {str(e)[:120]})") from None
        if pts and all(p is not None for p in pts):
            self._pts = sorted(pts)
            self._index = {p: i for i, p in enumerate(self._pts)}
            self._keys = sorted({self._index[p] for p in keys}) or [0]
        else:  # no time stamps: frames are counted from the start (seeking restarts the file)
            self._pts, self._index, self._keys = None, {}, [0]
        self._n = len(pts)
        self._container, self._stream, self._pid = c, s, os.getpid()

    def __len__(self) -> int:
        with self._lock:
            self._ensure_open()
            return self._n

    # -- decoding -------------------------------------------------------------------------------
    def _seek(self, key: int) -> None:
        """Position the decoder at key frame ``key`` (the start of the file without time stamps)."""
        self.seeks += 1
        if self._pts is None:
            self._container.seek(0)
            self._next = 0
        else:
            self._container.seek(int(self._pts[key]), stream=self._stream, backward=True, any_frame=False)
            self._next = None  # known from the first frame's time stamp
        self._frames = iter(self._container.decode(self._stream))

    def _decode_to(self, i: int):
        for attempt in range(2):
            key = self._keys[max(0, bisect.bisect_right(self._keys, i) - 1)]
            if attempt or self._frames is None or self._next is None or i < self._next or key > self._next:
                self._seek(0 if attempt else key)
            for frame in self._frames:
                self.decoded += 1
                if self._pts is not None and frame.pts in self._index:
                    k = self._index[frame.pts]
                else:
                    k = self._next if self._next is not None else 0
                self._next = k + 1
                if k == i:
                    return frame
                if k > i:  # the seek landed past the frame: try once more from the start
                    break
            else:
                self._frames = None
                if attempt:
                    break
        raise InputError(self.path, f"cannot decode video frame {i} (the video has {self._n} frames)")

    def __getitem__(self, i: int) -> np.ndarray:
        i = int(i)
        with self._lock:
            self._ensure_open()
            if i in self._cache:
                self._cache.move_to_end(i)
                return self._cache[i].copy()
            if not 0 <= i < self._n:
                raise InputError(self.path, f"has {self._n} video frames; frame {i} is not one of them")
            try:
                frame = self._decode_to(i)
                img = np.ascontiguousarray(frame.to_ndarray(format="rgb24"))
            except InputError:
                self._frames = None
                raise
            except Exception as e:  # av.error.FFmpegError subclasses for damaged streams
                self._frames = None
                raise InputError(self.path, f"cannot decode video frame {i} ({type(e).__name__}: {str(e)[:120]})") from None
            self._cache[i] = img
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
            return img.copy()


_VIDEOS: OrderedDict = OrderedDict()
_VIDEOS_MAX = 4
_VIDEOS_LOCK = threading.Lock()


def video_frames(path: str | Path) -> VideoFrames:
    """The process-wide :class:`VideoFrames` of a file (a few kept open)."""
    key = str(Path(path).resolve())
    with _VIDEOS_LOCK:
        v = _VIDEOS.get(key)
        if v is None:
            v = _VIDEOS[key] = VideoFrames(key)
            while len(_VIDEOS) > _VIDEOS_MAX:
                _VIDEOS.popitem(last=False)[1].close()
        else:
            _VIDEOS.move_to_end(key)
        return v


def load_video_color(record) -> np.ndarray:
    """The record's colour frame: frame ``record.extra["video_frame"]`` of the video ``color_path``."""
    img = video_frames(record.color_path)[record.extra["video_frame"]]
    if record.color_size is not None and (img.shape[1], img.shape[0]) != tuple(record.color_size):
        raise InputError(record.color_path, f"video frame {record.extra['video_frame']} is {img.shape[1]}x{img.shape[0]}, "
                         f"expected {record.color_size[0]}x{record.color_size[1]}")
    return img


def probe_video_color(record) -> None:
    """A cheap check that the record's frame exists (the video's packet index; nothing decoded)."""
    n = len(video_frames(record.color_path))
    if not 0 <= record.extra["video_frame"] < n:
        raise InputError(record.color_path, f"has {n} video frames; frame {record.extra['video_frame']} is not one of them")


__all__ = ["VideoFrames", "load_video_color", "probe_video_color", "video_frames", "video_header"]
