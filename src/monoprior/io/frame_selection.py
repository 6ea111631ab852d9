"""Frame selection: which source frames accompany each keyframe.

* :class:`KeyframeBuffer` / :func:`select_online_tuples`: the DeepVideoMVS online keyframe buffer, the
  test protocol of SimpleRecon, DoubleTake and MPF (docs/method.md §6.1). A frame becomes a keyframe
  when its DVMVS combined pose distance to the last keyframe is >= 0.1; the buffer holds the last 30
  keyframes; the sources of a keyframe are the (up to) 7 earlier keyframes in the buffer with the
  lowest penalty ``(R - R*)^2 + w (t - t*)^2`` with ``R* = 0``, ``t* = 0.15`` and ``w = 5`` when
  ``t < t*`` else 1. Tracking is lost (the buffer is cleared) after more than 30 consecutive invalid
  poses. Keyframes with fewer than 7 buffer sources are padded with earlier non-keyframes from the
  last 30 frames (SimpleRecon's test-tuple script), with repeats if still short. Everything is causal:
  sources always precede their keyframe.
* :func:`stride_tuples`: the "7 preceding frames with stride k" protocol (MPF's text says stride 1).
* :func:`crawl_training_tuples`: the DeepVideoMVS training crawler (SimpleRecon's train/val tuples,
  docs/method.md §5.4): chains of 8 frames whose consecutive members satisfy
  ``0.125 m <= combined distance <= 0.325 m`` and ``||t|| >= 0.0625 m``, 10 passes of
  (offset, multiplier m, direction), start every 3 frames, each frame used at most twice.
* Tuple files in SimpleRecon's text format: one tuple per line, ``scan_id kf_id src_id ...``.

Poses are ``world_T_cam`` 4x4 (numpy, float64). Pose distances use
:func:`monoprior.geometry.pose_distance_np`; they are in metres and so depend on the scene scale.
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..geometry import pose_distance_np
from .atomic import write_text_atomic
from .errors import InputError


def evenly_spaced(items: Sequence, n: int) -> list:
    """At most ``n`` of ``items`` spread evenly from the first to the last (all of them when there
    are no more than ``n``), in their order."""
    if n <= 0 or not len(items):
        return []
    idx = sorted({int(round(x)) for x in np.linspace(0, len(items) - 1, min(int(n), len(items)))})
    return [items[i] for i in idx]

# return codes of KeyframeBuffer.try_new_keyframe (DeepVideoMVS's numbering)
FIRST_FRAME = 0  # pose valid, buffer was empty: stored as the first keyframe (nothing to predict)
NEW_KEYFRAME = 1  # pose valid, far enough from the last keyframe: a new keyframe
NOT_KEYFRAME = 2  # pose valid, too close to the last keyframe
TRACKING_LOST = 3  # too many invalid poses in a row: the buffer was cleared
STILL_LOST = 4  # invalid pose, buffer already empty
POSE_MISSING = 5  # invalid pose, not yet long enough to call tracking lost


def _pose_valid(world_T_cam) -> bool:
    T = np.asarray(world_T_cam, dtype=np.float64)
    return T.shape == (4, 4) and bool(np.all(np.isfinite(T)))


@dataclass
class KeyframeBufferConfig:
    buffer_size: int = 30
    keyframe_pose_distance: float = 0.1
    optimal_t_measure: float = 0.15
    optimal_R_measure: float = 0.0
    short_t_weight: float = 5.0  # penalty weight on (t - t*)^2 when t < t*
    lost_after: int = 30  # tracking is lost after more than this many invalid poses in a row


class KeyframeBuffer:
    """The DeepVideoMVS online keyframe buffer. Feed poses one by one::

        buf = KeyframeBuffer()
        for i, T in enumerate(poses):
            if buf.try_new_keyframe(T, i) == NEW_KEYFRAME:
                sources = buf.get_sources(7)   # frame indices of the best earlier keyframes

    ``index`` is any hashable frame handle (an int index, a frame id); ``get_sources`` returns those
    handles, ordered by ascending penalty (best first).
    """

    def __init__(self, buffer_size: int = 30, keyframe_pose_distance: float = 0.1, optimal_t_measure: float = 0.15,
                 optimal_R_measure: float = 0.0, short_t_weight: float = 5.0, lost_after: int = 30):
        if buffer_size < 2:
            raise ValueError("buffer_size must be >= 2")
        self.cfg = KeyframeBufferConfig(buffer_size, keyframe_pose_distance, optimal_t_measure, optimal_R_measure,
                                        short_t_weight, lost_after)
        self.buffer: deque = deque(maxlen=buffer_size)  # (world_T_cam, index)
        self._lost_counter = 0

    def __len__(self) -> int:
        return len(self.buffer)

    def clear(self) -> None:
        self.buffer.clear()

    def state(self) -> tuple:
        """Everything :meth:`try_new_keyframe` changes, for :meth:`set_state` (to take a frame back)."""
        return list(self.buffer), self._lost_counter

    def set_state(self, state: tuple) -> None:
        buf, self._lost_counter = state
        self.buffer.clear()
        self.buffer.extend(buf)

    def penalty(self, t_measure: float, R_measure: float) -> float:
        c = self.cfg
        r_pen = (R_measure - c.optimal_R_measure) ** 2
        dt = t_measure - c.optimal_t_measure
        t_pen = (c.short_t_weight if dt < 0.0 else 1.0) * dt * dt
        return r_pen + t_pen

    def try_new_keyframe(self, world_T_cam, index=None) -> int:
        """Offer a frame; returns one of the module's return codes (``NEW_KEYFRAME`` when it is one)."""
        if not _pose_valid(world_T_cam):
            self._lost_counter += 1
            if self._lost_counter > self.cfg.lost_after:
                if len(self.buffer) > 0:
                    self.buffer.clear()
                    return TRACKING_LOST
                return STILL_LOST
            return POSE_MISSING
        self._lost_counter = 0
        T = np.asarray(world_T_cam, dtype=np.float64)
        if len(self.buffer) == 0:
            self.buffer.append((T, index))
            return FIRST_FRAME
        combined, _, _ = pose_distance_np(T, self.buffer[-1][0])
        if combined >= self.cfg.keyframe_pose_distance:
            self.buffer.append((T, index))
            return NEW_KEYFRAME
        return NOT_KEYFRAME

    def get_sources(self, num_sources: int = 7) -> list:
        """Handles of the (up to) ``num_sources`` earlier buffer keyframes with the lowest penalty
        relative to the newest keyframe, best first (ties: the more recent first)."""
        if len(self.buffer) < 2:
            return []
        ref = self.buffer[-1][0]
        scored = []
        for age, (T, idx) in enumerate(reversed(list(self.buffer)[:-1])):
            _, r, t = pose_distance_np(ref, T)
            scored.append((self.penalty(t, r), age, idx))
        scored.sort(key=lambda s: (s[0], s[1]))
        return [s[2] for s in scored[:num_sources]]


def pad_sources(srcs: list[int], index: int, recent_valid, num_sources: int, pad_window: int, rng) -> list[int]:
    """Fill a keyframe's source list up to ``num_sources``: first with randomly chosen earlier valid
    frames of the last ``pad_window`` (``rng``: a numpy Generator), then by repeating the sources."""
    if len(srcs) >= num_sources:
        return srcs
    used = set(srcs)
    cand = [j for j in recent_valid if j >= index - pad_window and j not in used]
    need = num_sources - len(srcs)
    if cand:
        take = rng.choice(len(cand), size=min(need, len(cand)), replace=False)
        srcs = srcs + [cand[k] for k in sorted(take.tolist())]
    k = 0
    base = list(srcs)
    while len(srcs) < num_sources and base:
        srcs.append(base[k % len(base)])
        k += 1
    return srcs


def select_online_tuples(poses_n44: Sequence[np.ndarray] | np.ndarray, num_sources: int = 7, buffer_size: int = 30,
                         keyframe_pose_distance: float = 0.1, optimal_t_measure: float = 0.15,
                         optimal_R_measure: float = 0.0, pad: bool = True, pad_window: int = 30,
                         seed: int | None = 0) -> list[tuple[int, list[int]]]:
    """Online (causal) keyframe tuples for a whole trajectory: ``[(kf_index, [src_indices...]), ...]``.

    One tuple per keyframe that has at least one earlier valid frame (the very first frame after a
    start or a tracking loss has none and gives no tuple). With ``pad``, keyframes with fewer than
    ``num_sources`` buffer sources are filled as SimpleRecon's test-tuple script does: with distinct
    random earlier non-keyframe frames (valid poses) from the last ``pad_window`` frames, then with
    repeats of what is there. ``seed`` fixes that randomness (None: unseeded). Without ``pad``,
    tuples may have fewer sources.
    """
    rng = np.random.default_rng(seed)
    buf = KeyframeBuffer(buffer_size, keyframe_pose_distance, optimal_t_measure, optimal_R_measure)
    out: list[tuple[int, list[int]]] = []
    recent_valid: deque = deque()  # indices of frames with valid poses since the last reset
    for i, T in enumerate(poses_n44):
        code = buf.try_new_keyframe(T, i)
        if code == TRACKING_LOST:
            recent_valid.clear()
        if code == NEW_KEYFRAME:
            srcs = buf.get_sources(num_sources)
            if pad:
                srcs = pad_sources(srcs, i, recent_valid, num_sources, pad_window, rng)
            out.append((i, srcs))
        if code in (FIRST_FRAME, NEW_KEYFRAME, NOT_KEYFRAME):
            recent_valid.append(i)
            while recent_valid and recent_valid[0] < i - pad_window:
                recent_valid.popleft()
    return out


def stride_tuples(num_frames: int, stride: int = 1, num_sources: int = 7) -> list[tuple[int, list[int]]]:
    """Causal fixed-stride tuples: keyframe ``i`` with sources ``i - stride, i - 2 stride, ...`` (nearest
    first). Only keyframes that have all ``num_sources`` sources are returned."""
    if stride < 1 or num_sources < 1:
        raise ValueError("stride and num_sources must be >= 1")
    first = stride * num_sources
    return [(i, [i - k * stride for k in range(1, num_sources + 1)]) for i in range(first, num_frames)]


# (offset, multiplier, backward) passes of the DeepVideoMVS training crawler
DVMVS_CRAWL_PASSES: tuple[tuple[int, float, bool], ...] = (
    (0, 1.0, False), (1, 0.666, True), (2, 1.5, False), (3, 0.8, True), (4, 1.25, False),
    (5, 1.0, True), (6, 0.666, False), (7, 1.5, True), (8, 0.8, False), (9, 1.25, True),
)


@dataclass
class CrawlConfig:
    tuple_length: int = 8  # 1 keyframe + 7 sources
    pose_dist_min: float = 0.125
    pose_dist_max: float = 0.325
    t_min: float = 0.0625
    crawl_step: int = 3
    max_uses: int = 2
    max_search: int = 200  # frames searched ahead for the next chain member
    passes: tuple[tuple[int, float, bool], ...] = DVMVS_CRAWL_PASSES


def _valid_step(T_a, T_b, m: float, cfg: CrawlConfig) -> bool:
    combined, _, t = pose_distance_np(T_a, T_b)
    return cfg.pose_dist_min * m <= combined <= cfg.pose_dist_max * m and t >= cfg.t_min * m


def crawl_training_tuples(poses_n44: Sequence[np.ndarray] | np.ndarray, cfg: CrawlConfig | None = None,
                          ) -> list[tuple[int, list[int]]]:
    """DeepVideoMVS-style training tuples ``[(kf_index, [src_indices...]), ...]``.

    For each pass (offset, m, direction) chains start at frames ``offset, offset + step, ...`` (counted
    from the end for backward passes). A chain grows greedily: its next member is the first later
    frame (in the pass direction, within ``max_search`` frames) whose pose step from the current
    member is valid (``0.125 m <= combined <= 0.325 m``, ``||t|| >= 0.0625 m``) and that has been used
    fewer than ``max_uses`` times. A chain that reaches ``tuple_length`` frames becomes a tuple (its
    first member is the keyframe, the rest its sources in chain order) and counts one use of each of
    its frames. Frames with invalid (non-finite) poses are never used. Sources may lie in the
    keyframe's future: training tuples need not be causal.
    """
    cfg = cfg or CrawlConfig()
    poses = [np.asarray(T, dtype=np.float64) for T in poses_n44]
    n = len(poses)
    valid = [_pose_valid(T) for T in poses]
    uses = np.zeros(n, dtype=np.int64)
    out: list[tuple[int, list[int]]] = []
    seen: set[tuple[int, ...]] = set()
    for offset, m, backward in cfg.passes:
        order = list(range(n - 1, -1, -1)) if backward else list(range(n))
        for start_pos in range(offset, n, cfg.crawl_step):
            start = order[start_pos]
            if not valid[start] or uses[start] >= cfg.max_uses:
                continue
            chain_pos = [start_pos]
            while len(chain_pos) < cfg.tuple_length:
                cur = order[chain_pos[-1]]
                nxt = None
                for p in range(chain_pos[-1] + 1, min(n, chain_pos[-1] + 1 + cfg.max_search)):
                    j = order[p]
                    if valid[j] and uses[j] < cfg.max_uses and _valid_step(poses[cur], poses[j], m, cfg):
                        nxt = p
                        break
                if nxt is None:
                    break
                chain_pos.append(nxt)
            if len(chain_pos) < cfg.tuple_length:
                continue
            chain = [order[p] for p in chain_pos]
            key = tuple(chain)
            if key in seen:
                continue
            seen.add(key)
            uses[chain] += 1
            out.append((chain[0], chain[1:]))
    return out


# ---------------------------------------------------------------- tuple files (SimpleRecon's format)

@dataclass(frozen=True)
class TupleRecord:
    scan_id: str
    kf_id: str
    src_ids: tuple[str, ...]

    def line(self) -> str:
        return " ".join((self.scan_id, self.kf_id) + tuple(self.src_ids))


def tuples_to_records(scan_id: str, tuples: Iterable[tuple[int, Sequence[int]]],
                      frame_ids: Sequence[str] | None = None) -> list[TupleRecord]:
    """Index tuples -> records with frame ids (``frame_ids[i]``, or ``str(i)`` when not given)."""
    name = (lambda i: str(i)) if frame_ids is None else (lambda i: str(frame_ids[i]))
    return [TupleRecord(str(scan_id), name(kf), tuple(name(s) for s in srcs)) for kf, srcs in tuples]


def write_tuple_file(path: str | os.PathLike, records: Iterable[TupleRecord]) -> None:
    """Write records atomically, one ``scan_id kf_id src_id ...`` line each."""
    lines = []
    for r in records:
        for tok in (r.scan_id, r.kf_id, *r.src_ids):
            if not tok or any(c.isspace() for c in tok):
                raise ValueError(f"tuple token {tok!r} is empty or contains whitespace")
        lines.append(r.line())
    write_text_atomic(path, "".join(line + "\n" for line in lines))


def read_tuple_file(path: str | os.PathLike, num_sources: int | None = None) -> list[TupleRecord]:
    """Read a SimpleRecon tuple file. Blank lines and ``#`` comments are skipped.

    Raises :class:`InputError` naming the file and line when a line has no source ids, or a number of
    sources other than ``num_sources`` (when given), or the file is missing or empty.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(p, "tuple file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(p, f"cannot read tuple file ({e})") from None
    out: list[TupleRecord] = []
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        toks = line.split()
        if len(toks) < 3:
            raise InputError(p, f"line {n}: expected 'scan_id frame_id src_id ...', got {raw.strip()!r}")
        if num_sources is not None and len(toks) - 2 != num_sources:
            raise InputError(p, f"line {n}: {len(toks) - 2} source ids, expected {num_sources}")
        out.append(TupleRecord(toks[0], toks[1], tuple(toks[2:])))
    if not out:
        raise InputError(p, "tuple file has no tuples")
    return out
