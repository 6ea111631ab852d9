"""Save and load MPF weights as safetensors, with the model config in the file's metadata."""

from __future__ import annotations

import json
import os
from pathlib import Path


from monoprior.io.atomic import atomic_path
from monoprior.io.errors import InputError

from .config import ModelConfig, config_differences, config_from_dict, config_to_dict

CONFIG_KEY = "monoprior_model_config"
FORMAT_KEY = "monoprior_format"
FORMAT = "mpf-weights-1"


def save_weights(model, path: str | os.PathLike, extra_metadata: dict | None = None) -> None:
    """Write ``model.state_dict()`` to ``path`` (safetensors, atomically) with the config in metadata."""
    from safetensors.torch import save_file

    sd = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    meta = {FORMAT_KEY: FORMAT, CONFIG_KEY: json.dumps(config_to_dict(model.cfg), sort_keys=True), "ablation": model.cfg.ablation}
    for k, v in (extra_metadata or {}).items():
        meta[str(k)] = v if isinstance(v, str) else json.dumps(v)
    with atomic_path(path) as tmp:
        save_file(sd, str(tmp), metadata=meta)


def read_config(path: str | os.PathLike) -> ModelConfig:
    """The model config stored in a weights file (InputError if absent or invalid)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "weights file not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as e:  # noqa: BLE001 - safetensors raises several types
        raise InputError(path, f"not a readable safetensors file ({e})") from None
    if CONFIG_KEY not in meta:
        raise InputError(path, "no MPF model config in the file's metadata (not saved by monoprior.model.save_weights?)")
    try:
        return config_from_dict(json.loads(meta[CONFIG_KEY]), stored=True)
    except ValueError as e:
        raise InputError(path, f"stored model config is invalid: {e}") from None


def load_weights(path: str | os.PathLike, device="cpu", cfg: ModelConfig | None = None):
    """Build the model stored in ``path`` and load its weights (strict).

    With ``cfg`` given (the user's options), the stored architecture must equal it: any difference is
    an InputError naming the fields; runtime-only options (cost-volume path, memory budget) are taken
    from ``cfg``, never from the file.
    """
    from safetensors.torch import load_file

    from .mpf import MPFModel

    stored = read_config(path)
    if cfg is not None:
        diff = config_differences(stored, cfg)
        if diff:
            desc = "; ".join(f"{k}: file has {a!r}, requested {b!r}" for k, a, b in ((k, *v) for k, v in diff.items()))
            raise InputError(path, f"weights do not match the requested model config ({desc})")
        use = cfg
    else:
        use = stored
    model = MPFModel(use)
    sd = load_file(str(path), device="cpu")
    try:
        model.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        raise InputError(path, f"weights do not fit the stored config: {str(e).splitlines()[0]}") from None
    return model.to(device)


def load_state_into(model, path: str | os.PathLike, strict: bool = True):
    """Load weights from ``path`` into an existing model. With ``strict=False`` the file's config may
    differ (e.g. base weights into a +F model: the new modules keep their initialisation); the
    (missing, unexpected) key lists are returned. With ``strict=True`` configs must match."""
    from safetensors.torch import load_file

    stored = read_config(path)
    if strict:
        diff = config_differences(stored, model.cfg)
        if diff:
            raise InputError(path, f"weights do not match the model config (differs in {', '.join(diff)})")
    sd = load_file(str(path), device="cpu")
    res = model.load_state_dict(sd, strict=strict)
    return res
