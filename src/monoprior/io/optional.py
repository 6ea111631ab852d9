"""Optional dependencies that need more than pip: one import helper that says what to install.

Open3D's wheels link Debian's ``libusb-1.0-0`` (and ``libgomp1``); on a machine without them
``import open3d`` fails with an ``ImportError`` naming the shared library. :func:`import_open3d`
turns either failure (not installed, or a system library missing) into a :class:`MissingDependency`
whose message names the package and the command that fixes it.
"""

from __future__ import annotations

import os

# shared library named in the loader's error -> the Debian package that provides it
SYSTEM_LIBRARIES = {"libusb-1.0.so": "libusb-1.0-0", "libgomp.so": "libgomp1"}


class MissingDependency(ImportError):
    """An optional dependency cannot be imported; ``fix`` is the command that installs it."""

    def __init__(self, message: str, fix: str):
        self.fix = fix
        super().__init__(f"{message}: {fix}")


def missing_system_package(error: BaseException) -> str | None:
    """The Debian package whose shared library an import error names (None if none known)."""
    text = str(error)
    return next((pkg for lib, pkg in SYSTEM_LIBRARIES.items() if lib in text), None)


def import_open3d(purpose: str = "this"):
    """``open3d``, or :class:`MissingDependency` naming what is missing and how to install it."""
    try:
        import open3d  # noqa: PLC0415
    except ModuleNotFoundError as e:
        if e.name != "open3d":
            raise
        raise MissingDependency(f"{purpose} needs open3d, which is not installed", "pip install open3d-cpu") from None
    except (ImportError, OSError) as e:
        pkg = missing_system_package(e)
        fix = f"apt-get install {pkg}" if pkg else "pip install --force-reinstall open3d-cpu"
        what = f"Debian's {pkg}" if pkg else "one of its libraries"
        raise MissingDependency(f"{purpose} needs open3d, which cannot load {what} ({type(e).__name__}: {e})", fix) from None
    return open3d


COLMAP_LOG_ENV = "MONOPRIOR_COLMAP_LOG"  # set (to anything) to keep COLMAP's own INFO log on stderr


def import_pycolmap(where, purpose: str, hint: str = ""):
    """``pycolmap`` for ``purpose`` (SfM, the pose refinement), with COLMAP's INFO log off: it logs a line
    per image it extracts and matches, hundreds per run, which bury run's own progress (its warnings and
    errors still show; :data:`COLMAP_LOG_ENV` keeps everything). Not installed: an
    :class:`~monoprior.io.errors.InputError` on ``where`` naming the extra to install, then ``hint``."""
    try:
        import pycolmap  # noqa: PLC0415
    except ImportError:
        from .errors import InputError

        raise InputError(where, f"{purpose} needs pycolmap (the sfm extra): pip install 'monoprior-fusion[sfm]'{hint}") from None
    if not os.environ.get(COLMAP_LOG_ENV):
        pycolmap.logging.minloglevel = pycolmap.logging.Level.WARNING.value
    return pycolmap


__all__ = ["COLMAP_LOG_ENV", "MissingDependency", "SYSTEM_LIBRARIES", "import_open3d", "import_pycolmap", "missing_system_package"]
