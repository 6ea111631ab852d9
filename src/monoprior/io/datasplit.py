"""The training / validation data split (``configs/data_split.json``) as a typed tree (:class:`DataSplit`),
read through :mod:`monoprior.config` (unknown keys and wrong types are one-line errors naming the field).

Paths in the split are relative to the repository root (``../shared/...`` for the real data,
``data/...`` for what ``scripts/build_training_data.py`` builds); the functions that resolve them take
that root. The test sets are not part of it (``configs/test_sets.json``, read only by
:func:`monoprior.pipeline.validation.load_test_sets`). It lives in ``io`` because both the training
data builder and the run's validation (``pipeline``) read it.
"""

from __future__ import annotations

import glob
from dataclasses import dataclass, field
from pathlib import Path

from monoprior.config import ConfigError, from_dict, load_file


@dataclass
class TemporalSplit:
    """A real sequence cut in time: a training head and a validation tail, ``guard_frames`` (at least 2 s
    of the copy's frame rate) between them in neither, so no training frame nearly repeats a validation one."""

    source: str
    train_dir: str
    val_dir: str
    val_tail_fraction: float
    guard_frames: int = 0
    # "number: ..." the data keeps the source's integer frame id (ICL), "index: ..." its position (TUM)
    frame_ids: str = "number"
    split: str = ""
    guard_note: str = ""

    def validate(self) -> None:
        if not 0 < self.val_tail_fraction < 1:
            raise ConfigError("val_tail_fraction", f"must be in (0, 1), got {self.val_tail_fraction:g}")
        if self.guard_frames < 0:
            raise ConfigError("guard_frames", f"must be >= 0, got {self.guard_frames}")

    def val_start(self, n: int) -> int:
        """Index of the first validation frame of a posed sequence of ``n`` frames."""
        return n - int(round(n * float(self.val_tail_fraction)))

    def parts(self, n: int) -> dict[str, range]:
        """``{train_dir: head, val_dir: tail}`` frame-index ranges of a posed sequence of ``n`` frames."""
        start = self.val_start(n)
        return {self.train_dir: range(0, max(start - self.guard_frames, 0)), self.val_dir: range(start, n)}

    def data_frame_id(self, frame_id: str, index: int) -> str:
        """The frame id the split writes for source frame ``frame_id`` at posed index ``index``."""
        return f"{int(frame_id):06d}" if self.frame_ids.startswith("number") else f"{index:06d}"


@dataclass
class SyntheticSplit:
    train_dir: str
    val_dir: str
    seed: int = 0
    textures: str | None = None
    photo_share: float = 0.3
    train_scenes: int = 0
    train_start_index: int = 0
    train_frames: int = 150
    val_scenes: int = 0
    val_start_index: int = 1000
    val_frames: int = 100
    # procedural halls (validation only): rooms --room-size / --room-height this large, whose far walls lie
    # beyond the trained planes' 5 m (the far range of an office or a hall)
    far_val_dir: str | None = None
    far_val_scenes: int = 0
    far_val_start_index: int = 3000
    far_val_frames: int = 100
    # procedural halls for training an experiment (``DataSplit.experiment_lists``), never the shipped weights'
    far_train_dir: str | None = None
    far_train_scenes: int = 0
    far_train_start_index: int = 4000
    far_train_frames: int = 150
    far_room_size: tuple[float, float] = (9.0, 14.0)
    far_room_height: tuple[float, float] = (2.8, 3.6)
    command: str = ""
    textures_note: str = ""
    far_val_note: str = ""
    far_train_note: str = ""


@dataclass
class ReplicaSplit:
    mesh: str
    poses: str
    K_at_size: tuple[float, float, float, float]
    dir: str
    stride: int = 1
    frames: int = 0
    split: str = "train"
    command: str = ""


@dataclass
class SingleViewSource:
    name: str
    train_part_of: str | None = None  # the temporal split whose training head it reads
    source: str | None = None  # else: a sequence of its own
    every: int = 10
    variants: int = 1


@dataclass
class SingleViewSplit:
    dir: str
    sources: list[SingleViewSource] = field(default_factory=list)
    seed: int = 0
    views: int = 8
    baseline_m: tuple[float, float] = (0.03, 0.2)
    command: str = ""
    description: str = ""
    excluded: str = ""


@dataclass
class PriorSplit:
    name: str
    weights: str
    cache: str
    cached_frames: str = ""


@dataclass
class PerturbedSet:
    """A validation set read again with pose error (``monoprior run --pose-noise``): the same frames
    and GT, seeded noise on every pose, so that the default is not chosen on exact poses alone."""

    base: str
    """the set it copies (a name of ``evaluation.sets``)"""
    pose_noise: str
    """the reader's --pose-noise T,R (metres, degrees per axis)"""
    description: str = ""


@dataclass
class EvaluationSplit:
    sets: dict[str, list[str]]
    tuples: str = ""
    icl_gt: str = ""
    perturbed: dict[str, PerturbedSet] = field(default_factory=dict)
    """copies of sets read with pose error (:class:`PerturbedSet`)"""
    native: dict[str, list[str]] = field(default_factory=dict)
    """real sequences of a source that no training list names (a held-out source), each folder (relative to
    the repository) read whole by its own reader, as ``monoprior run FOLDER`` reads it"""


@dataclass
class DataSplit:
    """``configs/data_split.json``."""

    image_size: tuple[int, int]
    train: list[str]
    val: list[str]
    prior: PriorSplit
    evaluation: EvaluationSplit
    root: str = "data"
    temporal: dict[str, TemporalSplit] = field(default_factory=dict)
    synthetic: SyntheticSplit | None = None
    replica: ReplicaSplit | None = None
    single_view: SingleViewSplit | None = None
    experiment_lists: dict[str, list[str]] = field(default_factory=dict)
    """further training lists, ``{name: entries}``, written as ``<name>.txt`` beside train_sequences.txt
    (an experiment's ``data.sequences``; the shipped weights train on ``train``)"""
    description: str = ""

    # -- folders ---------------------------------------------------------------------------------

    def data_root(self, repo: str | Path, override: str | Path | None = None) -> Path:
        return resolve(repo, override or self.root)

    def train_folders(self, root: Path) -> list[Path]:
        return expand(root, self.train)

    def val_folders(self, root: Path) -> list[Path]:
        return expand(root, self.val)

    def eval_sets(self, root: Path) -> dict[str, list[Path]]:
        return {name: expand(root, entries) for name, entries in self.evaluation.sets.items()}

    def tails(self) -> dict[str, TemporalSplit]:
        """``{val_dir: its temporal split}``."""
        return {t.val_dir: t for t in self.temporal.values()}


def resolve(repo: str | Path, p: str | Path) -> Path:
    p = Path(p)
    return p if p.is_absolute() else Path(repo) / p


TEST_SETS_FILE = "configs/test_sets.json"  # the test sets, apart from the split that training and selection read
REPO_ROOT = Path(__file__).resolve().parents[3]  # the source checkout this package runs from (src/monoprior/io/...)


def test_set_folders(repo: str | Path = REPO_ROOT, path: str | Path | None = None) -> dict[str, list[Path]]:
    """``{test set: its sequence folders}`` of ``repo``'s ``configs/test_sets.json`` (or of ``path``),
    resolved against ``repo`` whether or not they exist; ``{}`` without the file (an installed package)."""
    import json

    f = resolve(repo, path if path is not None else TEST_SETS_FILE)
    if not f.is_file():
        return {}
    return {name: [resolve(repo, e).resolve() for e in entries] for name, entries in json.loads(f.read_text())["sets"].items()}


def refuse_test_folders(folders, what: str, repo: str | Path = REPO_ROOT) -> None:
    """InputError naming the folder when one of ``folders`` is (or lies inside) a test set's folder:
    test sets are never trained on nor selected with (``what``: the use, e.g. "training data")."""
    tests = [(name, t) for name, ts in test_set_folders(repo).items() for t in ts]
    for f in folders:
        p = Path(f).resolve()
        for name, t in tests:
            if p == t or t in p.parents:
                from monoprior.io.errors import InputError

                raise InputError(f, f"is in the test set {name!r} ({TEST_SETS_FILE}): test sets are never {what}")


def expand(root: Path, entries) -> list[Path]:
    """Folders of ``entries`` (relative to ``root``; glob patterns allowed), sorted, existing only."""
    out: list[Path] = []
    for e in entries:
        pat = str(Path(root) / e)
        if any(c in e for c in "*?["):
            out.extend(Path(h) for h in sorted(glob.glob(pat)) if Path(h).is_dir())
        elif Path(pat).is_dir():
            out.append(Path(pat))
    return out


def load_split(path: str | Path) -> DataSplit:
    """The split file as a :class:`DataSplit` (ConfigError naming the file and the field)."""
    from monoprior.config import validate

    data = load_file(path)
    try:
        split = from_dict(DataSplit, data, "")
        validate(split)
    except ConfigError as e:
        raise ConfigError(str(path), str(e)) from None
    return split


__all__ = ["REPO_ROOT", "TEST_SETS_FILE", "DataSplit", "EvaluationSplit", "PerturbedSet", "PriorSplit", "ReplicaSplit",
           "SingleViewSource", "SingleViewSplit", "SyntheticSplit", "TemporalSplit", "expand", "load_split", "refuse_test_folders",
           "resolve", "test_set_folders"]
