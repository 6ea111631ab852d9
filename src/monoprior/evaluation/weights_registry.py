"""Named MPF weights shipped with the package, and resolution of ``--weights``.

``--weights`` is either a path to a ``.safetensors`` file written by
:func:`monoprior.model.save_weights`, or a name registered in ``monoprior/weights/registry.json``
(package data: ``{"NAME": {"file": "NAME.safetensors", "description": ..., "sha256": ...}}``).
Only safetensors are accepted (loading them cannot run code). With no weights at all, callers build
a randomly initialised model and must warn that its depth is untrained.

Entries may carry ``kind`` ("mpf" or "prior"), ``default_for_prior`` (an MPF entry that is the default
for that prior) and ``prior_weights`` (the registered prior weights it was trained with):
:func:`resolve_run_defaults` uses them when ``monoprior run`` is given no ``--weights``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from monoprior.io.errors import InputError

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
REGISTRY_FILE = WEIGHTS_DIR / "registry.json"


@dataclass(frozen=True)
class WeightsEntry:
    name: str
    path: Path
    description: str = ""
    sha256: str | None = None
    meta: dict | None = None  # the whole registry entry


def registered_weights(registry_file: Path | None = None) -> dict[str, WeightsEntry]:
    """Registered names whose file is present (a missing registry means none)."""
    reg = Path(registry_file) if registry_file is not None else REGISTRY_FILE
    if not reg.is_file():
        return {}
    try:
        data = json.loads(reg.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise InputError(reg, f"weights registry is not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise InputError(reg, "weights registry must be a JSON object of name -> entry")
    out = {}
    for name, entry in data.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("file"), str):
            raise InputError(reg, f"weights registry entry {name!r} needs a 'file' string")
        p = (reg.parent / entry["file"]).resolve()
        if reg.parent.resolve() not in p.parents:  # confined to the weights folder
            raise InputError(reg, f"weights registry entry {name!r} points outside the weights folder")
        if p.is_file():
            out[str(name)] = WeightsEntry(str(name), p, str(entry.get("description", "")), entry.get("sha256"), dict(entry))
    return out


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def resolve_weights(spec: str | None, registry_file: Path | None = None) -> Path | None:
    """Path of the weights named by ``spec`` (a file path or a registered name); None for no weights.

    InputError when ``spec`` is neither an existing ``.safetensors`` file nor a registered name, or
    when a registered file's checksum does not match.
    """
    if spec is None or str(spec).strip() == "":
        return None
    spec = str(spec)
    reg = registered_weights(registry_file)
    if spec in reg:
        e = reg[spec]
        if e.sha256 and file_sha256(e.path) != e.sha256:
            raise InputError(e.path, f"registered weights {spec!r} fail their sha256 check (corrupt install?)")
        return e.path
    p = Path(spec).expanduser()
    if p.exists():
        if not p.is_file():
            raise InputError(p, "weights must be a .safetensors file, not a folder")
        if p.suffix.lower() != ".safetensors":
            raise InputError(p, "weights must be a .safetensors file (pickled checkpoints are refused: they can run code)")
        return p
    known = ", ".join(sorted(reg)) or "none are installed yet"
    raise InputError(p, f"weights not found: neither a file nor a registered name (registered: {known})")


UNTRAINED_NAMES = ("none", "untrained", "random")


def resolve_prior_weights(spec: str | None, registry_file: Path | None = None) -> str | None:
    """A registered name -> its packaged file (checksum-checked); anything else unchanged (a path)."""
    if spec is None:
        return None
    if str(spec) in registered_weights(registry_file):
        return str(resolve_weights(spec, registry_file))
    return str(spec)


def default_prior_weights(prior: str | None, registry_file: Path | None = None) -> str | None:
    """The registered weights of a prior that ships its own (``learned``: ``learned-prior-lite``), as a
    path; None when the prior has none installed (e.g. FastDepth, whose file the user gives)."""
    from monoprior.priors import canonical_name

    if not prior:
        return None
    want = canonical_name(prior)
    for name, e in sorted(registered_weights(registry_file).items()):
        m = e.meta or {}
        if m.get("kind") == "prior" and m.get("prior") == want:
            return str(resolve_weights(name, registry_file))
    return None


# priors that have no network trained with them -> the prior whose network they run with: the sensor's
# depth is a metric depth map with holes and noise, the kind FastDepth's is
NETWORK_FOR_PRIOR = {"sensor": "fastdepth"}


FAR_AUTO = "auto"  # --estimator.hybrid.far-weights: the registered far-range network for the run's prior


def far_weights_for(prior: str | None, registry_file: Path | None = None) -> str | None:
    """The registered far-range network for runs with ``prior`` (an entry whose ``far_for_prior`` names
    it: ``mpf-lite-far`` for the ``learned`` prior), or None when none is installed."""
    from monoprior.priors import canonical_name

    if not prior:
        return None
    want = canonical_name(prior)
    return next((name for name, e in sorted(registered_weights(registry_file).items())
                 if (e.meta or {}).get("far_for_prior") == want), None)


def resolve_run_defaults(weights: str | None, prior: str | None, prior_weights: str | None,
                         registry_file: Path | None = None) -> tuple[str | None, str | None, str | None, str | None]:
    """``(weights, prior, prior_weights, note)`` for a run.

    * ``weights`` "none" / "untrained" / "random": no weights (a random model, warned by the caller);
    * ``weights`` None: the registered MPF weights that are the default for the prior (``--prior``; else
      FastDepth when only ``--prior-weights`` is given; else the self-contained ``learned`` default,
      which needs its registered prior weights), or None when none is installed;
    * registered names in ``prior_weights`` become paths. ``note`` says what default was chosen.
    """
    from monoprior.priors import canonical_name

    note = None
    if weights is not None and str(weights).strip().lower() in UNTRAINED_NAMES:
        return None, prior, resolve_prior_weights(prior_weights, registry_file), None
    reg = registered_weights(registry_file)
    if weights is None and reg:
        want = canonical_name(prior) if prior else ("fastdepth" if prior_weights else "learned")
        # a prior without a network of its own runs the network trained with the nearest kind of prior
        net_prior = NETWORK_FOR_PRIOR.get(want, want)
        for name, e in sorted(reg.items()):
            m = e.meta or {}
            if m.get("kind", "mpf") != "mpf" or m.get("default_for_prior") != net_prior or want == "none":
                continue
            pw = prior_weights
            if want == net_prior:
                if pw is None and m.get("prior_weights"):
                    if m["prior_weights"] not in reg:
                        continue  # its prior is not installed
                    pw = m["prior_weights"]
                if pw is None and want != "learned":
                    continue  # e.g. FastDepth: the user supplies the .tflite; without it this default cannot run
            weights, prior, prior_weights = name, want, pw
            note = f"using the shipped default weights {name!r} with the {want!r} prior" + (
                f" (the network trained with the {net_prior!r} prior)" if net_prior != want else "")
            break
    if prior_weights is None:  # a prior that ships its weights never runs randomly initialised by default
        prior_weights = default_prior_weights(prior, registry_file)
    return weights, prior, resolve_prior_weights(prior_weights, registry_file), note


__all__ = ["NETWORK_FOR_PRIOR", "REGISTRY_FILE", "UNTRAINED_NAMES", "default_prior_weights", "resolve_prior_weights", "resolve_run_defaults", "WEIGHTS_DIR", "WeightsEntry", "file_sha256", "registered_weights", "resolve_weights"]
