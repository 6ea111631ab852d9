"""One way to read, check, override and write the project's typed configs (dataclass trees).

Every config the user can set (the run's, training's, the model's, the plane sweep's, the data
split) is a dataclass, possibly nested. This package, at the bottom of the stack (it imports nothing
of ours), gives all of them the same mechanics:

* :func:`from_dict` builds a dataclass tree from a plain mapping (a JSON or YAML file's contents):
  every value is checked against the field's annotation (``int``, ``float``, ``bool``, ``str``,
  ``Literal``, ``Optional`` / unions, ``tuple`` / ``list`` / ``dict``, nested dataclasses), unknown keys
  are errors, missing keys take the defaults (or those of a ``base`` instance);
* :func:`validate` runs each node's own ``validate()`` and prefixes its message with the field path;
* :func:`apply_overrides` sets dotted fields (``filter.rel_threshold=0.07``) from command-line strings;
* :func:`to_dict` / :func:`dumps` / :func:`load_file` turn a tree into JSON or YAML text and back;
* :func:`flatten` / :func:`differences` compare two trees field by field.

Every fault raises :class:`ConfigError`, whose message starts with the dotted field name and shows
the bad value (``filter.rel_threshold: must be in (0, 1), got 2``).
"""

from .tree import (
    ConfigError,
    apply_overrides,
    coerce,
    differences,
    dumps,
    field_type,
    flatten,
    from_dict,
    hints,
    load_file,
    option_flag,
    parse_value,
    to_dict,
    validate,
)

__all__ = [
    "ConfigError",
    "apply_overrides",
    "coerce",
    "differences",
    "dumps",
    "field_type",
    "flatten",
    "from_dict",
    "hints",
    "load_file",
    "option_flag",
    "parse_value",
    "to_dict",
    "validate",
]
