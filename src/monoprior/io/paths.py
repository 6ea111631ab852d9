"""Paths named inside data files (list files, manifests) must stay inside the data folder.

A sequence's own list files (TUM ``rgb.txt``, ICL ``associations.txt``...) could name any file on the
machine (``../../etc/passwd``, ``/home/me/.ssh/id_rsa``). :func:`inside` checks a relative entry
lexically (no ``..`` escaping the root, not absolute) without resolving symlinks, so a data root
laid out with links to other disks keeps working; the JSON manifest resolves symlinks as well
(see io/readers/manifest.py) unless ``allow_outside`` is set.
"""

from __future__ import annotations

import os
from pathlib import Path


def escapes(rel: str) -> bool:
    """True when ``rel`` is absolute or its ``..`` components climb above its base folder."""
    if not rel or os.path.isabs(rel) or rel.startswith("~"):
        return True
    norm = os.path.normpath(rel)
    return norm == ".." or norm.startswith(".." + os.sep)


def inside(root: Path, rel: str, allow_outside: bool = False) -> Path | None:
    """``root / rel`` when it stays inside ``root`` (or ``allow_outside``), else None."""
    if not allow_outside and escapes(rel):
        return None
    return Path(root) / rel
