"""Procedural, seamlessly tiling textures (and an optional folder of the user's photos).

Every generator returns an ``(S, S, 3)`` float32 albedo in [0, 1] that tiles without seams (all
frequencies are whole multiples of the tile), built only from the ``numpy.random.Generator`` it is
given, so the same seed gives the same texture bit for bit.

Kinds: ``plain`` (textureless, the hard case for matching), ``noise`` (fine, band-limited noise),
``stripes`` and ``checkers`` (repetitive patterns), ``wood`` (rings with noisy grain), ``fabric``
(woven threads), and ``photo`` (a user image, see :func:`load_photo_textures`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from monoprior.io.errors import InputError

KINDS = ("plain", "noise", "stripes", "checkers", "wood", "fabric")
PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def periodic_noise(rng: np.random.Generator, size: int, cutoff: float, power: float = 1.0) -> np.ndarray:
    """Zero-mean, unit-std tiling noise (S, S): white noise low-passed in Fourier space.

    ``cutoff`` is the highest kept frequency in cycles per tile; ``power`` shapes a 1/f^power falloff.
    """
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size) * size
    fr = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    filt = np.where(fr <= cutoff, 1.0 / np.maximum(fr, 1.0) ** power, 0.0)
    filt[0, 0] = 0.0
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * filt))
    std = out.std()
    return out / std if std > 0 else out


def _colour(rng: np.random.Generator, sat: tuple[float, float] = (0.05, 0.6), val: tuple[float, float] = (0.35, 0.95)):
    """A random RGB colour from hue, saturation and value ranges."""
    h = rng.uniform(0, 1)
    s = rng.uniform(*sat)
    v = rng.uniform(*val)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    return v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a[None, None, :] * (1.0 - t[..., None]) + b[None, None, :] * t[..., None]


def make_texture(kind: str, rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """One procedural texture of ``kind`` (see :data:`KINDS`), (S, S, 3) float32 in [0, 1]."""
    n = size
    y, x = np.meshgrid(np.arange(n) / n, np.arange(n) / n, indexing="ij")  # [0, 1) per tile
    c1 = _colour(rng)
    c2 = _colour(rng)
    if kind == "plain":
        # Large textureless surfaces: one (mostly muted) colour, a faint, very low-frequency tint only.
        c1 = _colour(rng, sat=(0.0, 0.3), val=(0.5, 0.95))
        t = 0.5 + 0.015 * periodic_noise(rng, n, 2.0)
        img = c1[None, None, :] * (0.97 + 0.06 * t[..., None])
    elif kind == "noise":
        t = periodic_noise(rng, n, rng.uniform(n / 8, n / 2), power=rng.uniform(0.0, 1.0))
        img = _mix(c1, c2, np.clip(0.5 + 0.25 * t, 0, 1))
    elif kind == "stripes":
        k = int(rng.integers(4, 17))
        duty = rng.uniform(0.3, 0.7)
        t = ((x * k) % 1.0 < duty).astype(np.float64)
        if rng.uniform() < 0.5:
            t = np.maximum(t, ((y * k) % 1.0 < 0.15).astype(np.float64))
        img = _mix(c1, c2, t)
    elif kind == "checkers":
        k = int(rng.integers(2, 9))
        t = ((np.floor(x * 2 * k) + np.floor(y * 2 * k)) % 2).astype(np.float64)
        grout = ((x * 2 * k) % 1.0 < 0.04) | ((y * 2 * k) % 1.0 < 0.04)
        img = _mix(c1, c2, t)
        img[grout] = 0.5 * img[grout]
    elif kind == "wood":
        base = np.array([0.55, 0.36, 0.2]) * rng.uniform(0.6, 1.3)
        dark = base * rng.uniform(0.5, 0.75)
        warp = periodic_noise(rng, n, 6.0, power=1.5)
        rings = int(rng.integers(6, 20))
        t = 0.5 + 0.5 * np.sin(2 * np.pi * (rings * y + 0.6 * warp))
        grain = periodic_noise(rng, n, n / 3)
        img = _mix(np.clip(base, 0, 1), np.clip(dark, 0, 1), np.clip(t**3 + 0.08 * grain, 0, 1))
    elif kind == "fabric":
        k = int(rng.choice([16, 32, 64]))
        warp_t = 0.5 + 0.5 * np.sin(2 * np.pi * k * x)
        weft_t = 0.5 + 0.5 * np.sin(2 * np.pi * k * y)
        over = ((np.floor(x * k) + np.floor(y * k)) % 2).astype(np.float64)
        t = over * warp_t + (1 - over) * weft_t
        fuzz = periodic_noise(rng, n, n / 2)
        img = _mix(c1, c1 * 0.6, np.clip(0.7 * t + 0.1 * fuzz, 0, 1))
    else:
        raise ValueError(f"unknown texture kind {kind!r}; expected one of {KINDS}")
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def list_photo_files(folder: str | Path, limit: int | None = None) -> list[Path]:
    """Image files of a texture folder, sorted by name (at most ``limit``). Raises
    :class:`InputError` when the folder is missing or has no images."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "texture folder not found" if not folder.exists() else "not a folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES and p.is_file())
    if limit is not None:
        files = files[:limit]
    if not files:
        raise InputError(folder, f"no images ({', '.join(PHOTO_SUFFIXES)}) in the texture folder")
    return files


def load_photo_texture(path: str | Path, max_side: int = 512) -> np.ndarray:
    """One photo as a seamless float32 texture in [0, 1]: mirrored into a 2x2 tile so that it wraps
    without seams, the photo resized first so that the tile's longer side is at most ``max_side``."""
    from PIL import Image

    from monoprior.io.images import read_color

    img = read_color(path)
    h, w = img.shape[:2]
    s = min(1.0, max_side / 2 / max(h, w))
    if s < 1.0:
        img = np.asarray(Image.fromarray(img).resize((max(1, round(w * s)), max(1, round(h * s))), Image.BILINEAR))
    tile = np.concatenate([img, img[:, ::-1]], 1)
    tile = np.concatenate([tile, tile[::-1]], 0)
    return tile.astype(np.float32) / 255.0


def load_photo_textures(folder: str | Path, max_side: int = 512, limit: int = 64) -> list[np.ndarray]:
    """User photos from ``folder`` as float32 textures in [0, 1] (sorted by name, at most ``limit``),
    each as :func:`load_photo_texture` makes it. Raises :class:`InputError` when the folder has no
    images."""
    return [load_photo_texture(p, max_side) for p in list_photo_files(folder, limit)]
