"""Helpers shared by the sub-commands (the reader options are a config section: io.readers.options)."""

from __future__ import annotations


def print_result(obj, as_json: bool, render) -> None:
    """Print ``obj`` as one JSON object (NaN -> null) or as ``render(obj)`` text, then flush."""
    import json
    import sys

    from monoprior.io.atomic import finite_json

    print(json.dumps(finite_json(obj), allow_nan=False) if as_json else render(obj))
    sys.stdout.flush()
