"""Optional dependencies that need more than pip: one import helper that says what to install.

Open3D's wheels link Debian's ``libusb-1.0-0`` (and ``libgomp1``); on a machine without them
``import open3d`` fails with an ``ImportError`` naming the shared library. :func:`import_open3d`
turns either failure (not installed, or a system library missing) into a :class:`MissingDependency`
whose message names the package and the command that fixes it.
"""

from __future__ import annotations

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


__all__ = ["MissingDependency", "SYSTEM_LIBRARIES", "import_open3d", "missing_system_package"]
