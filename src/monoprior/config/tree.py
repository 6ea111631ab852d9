"""Dataclass trees <-> plain mappings, with type checks that name the field (see the package doc)."""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A bad config value or key. ``key`` is the dotted field name ('' for the whole tree); ``str(e)``
    is one line, ``"<key>: <problem>"``."""

    def __init__(self, key: str, problem: str):
        self.key = key
        self.problem = " ".join(str(problem).split())
        super().__init__(f"{key}: {self.problem}" if key else self.problem)


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def hints(cls) -> dict:
    """The resolved annotations of dataclass ``cls`` (``from __future__ import annotations`` safe)."""
    try:
        return typing.get_type_hints(cls)
    except Exception:  # pragma: no cover - unresolvable annotations: fall back to the raw ones
        return {f.name: f.type for f in fields(cls)}


def _is_union(tp) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _type_name(tp) -> str:
    if _is_union(tp):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if typing.get_origin(tp) is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def to_dict(obj) -> Any:
    """The plain JSON / YAML structure of a (nested) dataclass: tuples become lists, paths strings."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


def coerce(value, tp, where: str, base=None):
    """``value`` checked against / converted to the annotation ``tp``; ConfigError naming ``where``.
    ``base``: for a dataclass-typed field, the instance whose values fill keys the mapping lacks."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if _is_union(tp):
        if value is None and type(None) in args:
            return None
        members = [a for a in args if a is not type(None)]
        for a in members:  # an exact type first (so 1 stays an int in int | float)
            if isinstance(a, type) and not is_dataclass(a) and type(value) is a:
                return value
        for a in members:
            try:
                return coerce(value, a, where, base if is_dataclass(a) and isinstance(base, a) else None)
            except ConfigError:
                continue
        raise ConfigError(where, f"expected {_type_name(tp)}, got {value!r}")
    if is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(where, f"expected a mapping of {tp.__name__} fields, got {value!r}")
        return from_dict(tp, value, where, base=base)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(where, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(where, f"expected {len(args)} values, got {len(value)} ({list(value)!r})")
        return tuple(coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args or [Any] * len(value))))
    if origin is list or tp is list:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(where, f"expected a list, got {value!r}")
        a = args[0] if args else Any
        return [coerce(v, a, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(where, f"expected a mapping, got {value!r}")
        if len(args) == 2:
            return {coerce(k, args[0], where): coerce(v, args[1], _join(where, str(k))) for k, v in value.items()}
        return dict(value)
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(where, f"must be one of {', '.join(repr(a) for a in args)}, got {value!r}")
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(where, f"expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ConfigError(where, f"expected a whole number, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(where, f"expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)
        raise ConfigError(where, f"expected a string, got {value!r}")
    if tp is Path:
        if isinstance(value, (str, Path)):
            return Path(value)
        raise ConfigError(where, f"expected a path, got {value!r}")
    return value


def from_dict(cls, data: dict, where: str = "", base=None):
    """Dataclass ``cls`` from a mapping. Unknown keys are errors (listing the known ones); missing keys
    take ``base``'s values when given (nested mappings merge into ``base``'s nested nodes), else the
    defaults. The node's ``__post_init__`` / constructor errors come back as ConfigError at ``where``."""
    if not isinstance(data, dict):
        raise ConfigError(where, f"expected a mapping of {cls.__name__} fields, got {type(data).__name__}")
    known = {f.name: f for f in fields(cls) if f.init}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(_join(where, unknown[0]), f"unknown key; {where or cls.__name__} has: {', '.join(known)}")
    tps = hints(cls)
    kw = {}
    for k, v in data.items():
        sub_base = getattr(base, k, None) if base is not None else None
        kw[k] = coerce(v, tps.get(k, Any), _join(where, k), base=sub_base)
    try:
        if base is not None:
            return dataclasses.replace(base, **kw)
        return cls(**kw)
    except (ValueError, TypeError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(where or cls.__name__, str(e)) from None


def validate(obj, where: str = "") -> None:
    """Run every node's ``validate()`` (a method that raises ValueError for bad values), depth first;
    the message gets the node's dotted path in front (a ConfigError from a node keeps its own key
    under the node's path)."""
    if isinstance(obj, dict):  # a mapping of nodes: each under its key
        for k, v in obj.items():
            validate(v, _join(where, str(k)))
        return
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            validate(v, f"{where}[{i}]")
        return
    if not (is_dataclass(obj) and not isinstance(obj, type)):
        return
    for f in fields(obj):
        validate(getattr(obj, f.name), _join(where, f.name))
    check = getattr(obj, "validate", None)
    if callable(check):
        try:
            check()
        except ConfigError as e:
            raise ConfigError(_join(where, e.key), e.problem) from None
        except ValueError as e:
            raise ConfigError(where, str(e)) from None


def option_flag(cls, key: str) -> str:
    """The command-line name of the dotted field ``key`` of tree ``cls`` as a generated parser spells it:
    ``--`` + the path in kebab case, every section up to one marked ``tyro.conf.OmitArgPrefixes`` left out
    (``filter.rel`` -> ``--filter.rel``, ``reader.stride`` -> ``--stride``)."""
    parts, node, keep = key.split("."), cls, []
    for i, part in enumerate(parts):
        tp = hints_with_extras(node).get(part) if is_dataclass(node) else None
        if tp is not None and i < len(parts) - 1 and _omits_prefix(tp):
            keep = []  # everything up to here has no prefix on the command line
        else:
            keep.append(_cli_name(tp) or part)
        node = _base(tp) if tp is not None else None
    return "--" + ".".join(keep).replace("_", "-")


def _cli_name(tp) -> str | None:
    """A field's own command-line name (``tyro.conf.arg(name=...)``), if it has one."""
    return next((m.name for m in getattr(tp, "__metadata__", ()) if getattr(m, "name", None)), None)


def hints_with_extras(cls) -> dict:
    try:
        return typing.get_type_hints(cls, include_extras=True)
    except Exception:  # pragma: no cover
        return {}


def _base(tp):
    """The type under ``Annotated[...]`` (and an Optional's non-None member)."""
    if getattr(tp, "__metadata__", None) is not None:
        tp = typing.get_args(tp)[0]
    if _is_union(tp):
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        tp = members[0] if len(members) == 1 else tp
    return tp


def _omits_prefix(tp) -> bool:
    meta = getattr(tp, "__metadata__", ())
    if not meta:
        return False
    try:
        from tyro import conf
    except ImportError:  # pragma: no cover - tyro is a dependency
        return False
    marker = typing.get_args(conf.OmitArgPrefixes[int])[1:]
    return any(m in marker for m in meta)


def field_type(obj, dotted: str):
    """The declared type of a dotted field of the tree ``obj`` (ConfigError for an unknown name)."""
    parts = dotted.split(".")
    node, tp = obj, type(obj)
    for i, p in enumerate(parts):
        if not (is_dataclass(node) and not isinstance(node, type)):
            raise ConfigError(dotted, f"{'.'.join(parts[:i])} has no fields")
        names = [f.name for f in fields(node)]
        if p not in names:
            pre = ".".join(parts[:i])
            raise ConfigError(dotted, f"unknown key; {pre or 'the top level'} has: {', '.join(names)}")
        tp = hints(type(node))[p]
        node = getattr(node, p)
    if tp is Any and node is not None:
        return type(node)
    return tp


def parse_value(text: str, tp):
    """A command-line string for a field of type ``tp``: strings stay strings, ``none`` / ``null`` is None
    where allowed, everything else is read as YAML (numbers, true / false, ``[a, b]``, ``{k: v}``)."""
    members = [a for a in typing.get_args(tp) if a is not type(None)] if _is_union(tp) else [tp]
    if _is_union(tp) and type(None) in typing.get_args(tp) and text.strip().lower() in ("none", "null", "~", ""):
        return None
    if members == [str] or members == [Path]:
        return text
    import yaml

    try:
        value = yaml.safe_load(text)
    except Exception:
        return text
    if isinstance(value, str) and float in members:  # YAML 1.1 reads 2e-4 (no dot) as a string
        try:
            return float(value)
        except ValueError:
            pass
    return text if value is None else value


def apply_overrides(obj, overrides: list[tuple[str, Any]], parse: bool = True):
    """A new tree with ``(dotted_name, value)`` pairs applied in order; string values are parsed for
    the field's type when ``parse``. Each value is checked as :func:`from_dict` checks a file's."""
    for key, value in overrides:
        tp = field_type(obj, key)
        if parse and isinstance(value, str):
            value = parse_value(value, tp)
        obj = _set(obj, key.split("."), coerce(value, tp, key), key)
    return obj


def _set(node, parts: list[str], value, key: str):
    if len(parts) == 1:
        try:
            return dataclasses.replace(node, **{parts[0]: value})
        except (ValueError, TypeError) as e:
            raise ConfigError(key, str(e)) from None
    child = _set(getattr(node, parts[0]), parts[1:], value, key)
    return dataclasses.replace(node, **{parts[0]: child})


def flatten(d: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (empty mappings stay leaves)."""
    out = {}
    for k, v in d.items():
        key = _join(prefix, str(k))
        if isinstance(v, dict) and v:
            out.update(flatten(v, key))
        else:
            out[key] = v
    return out


def differences(a, b, ignore: tuple[str, ...] = ()) -> dict[str, tuple[Any, Any]]:
    """``{dotted_name: (a's value, b's value)}`` for every leaf in which two trees differ; a name in
    ``ignore`` skips that leaf or the whole subtree under it."""
    fa, fb = flatten(to_dict(a)), flatten(to_dict(b))
    out = {}
    for k in sorted(set(fa) | set(fb)):
        if any(k == i or k.startswith(i + ".") for i in ignore):
            continue
        if fa.get(k) != fb.get(k):
            out[k] = (fa.get(k), fb.get(k))
    return out


def load_file(path: str | Path) -> dict:
    """A JSON or YAML file (YAML through ``safe_load`` only) as a mapping; ConfigError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(str(path), "config file not found")
    try:
        text = path.read_text(encoding="utf-8")
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as e:
        raise ConfigError(str(path), f"cannot parse the config ({type(e).__name__}: {e})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(str(path), f"a config must be a mapping of fields, got {type(data).__name__}")
    return data


def dumps(obj, fmt: str = "json") -> str:
    """The tree as JSON (2-space indent, key order = field order) or YAML text, ending with a newline."""
    d = to_dict(obj) if is_dataclass(obj) else obj
    if fmt == "json":
        return json.dumps(d, indent=2) + "\n"
    if fmt == "yaml":
        import yaml

        return yaml.safe_dump(d, sort_keys=False)
    raise ValueError(f"format must be 'json' or 'yaml', got {fmt!r}")
