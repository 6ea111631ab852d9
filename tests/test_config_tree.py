"""monoprior.config: one reader / checker / overrider / writer for every typed config tree."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import pytest

from monoprior.config import (
    ConfigError,
    apply_overrides,
    differences,
    dumps,
    field_type,
    from_dict,
    load_file,
    parse_value,
    to_dict,
    validate,
)


@dataclass
class Inner:
    rel: float = 0.05
    views: int = 3
    mode: Literal["fast", "exact"] = "fast"

    def validate(self):
        if not 0 < self.rel < 1:
            raise ValueError(f"rel must be in (0, 1), got {self.rel:g}")


@dataclass
class Outer:
    name: str = "x"
    size: tuple[int, int] = (4, 3)
    limit: float | None = None
    tags: list[str] = field(default_factory=list)
    inner: Inner = field(default_factory=Inner)
    flag: bool = False


def test_round_trip_through_json_and_yaml(tmp_path):
    cfg = Outer(name="y", size=(8, 6), limit=2.5, tags=["a", "b"], inner=Inner(rel=0.1, views=2, mode="exact"), flag=True)
    for fmt, name in (("json", "c.json"), ("yaml", "c.yaml")):
        (tmp_path / name).write_text(dumps(cfg, fmt))
        back = from_dict(Outer, load_file(tmp_path / name))
        assert back == cfg and differences(cfg, back) == {}
    assert to_dict(cfg)["size"] == [8, 6] and isinstance(from_dict(Outer, to_dict(cfg)).size, tuple)


def test_errors_name_the_field_and_the_value():
    cases = [({"inner": {"views": "many"}}, "inner.views", "'many'"),
             ({"inner": {"mode": "slow"}}, "inner.mode", "'slow'"),
             ({"size": [1, 2, 3]}, "size", "3"),
             ({"flag": "yes"}, "flag", "'yes'"),
             ({"inner": {"rell": 1}}, "inner.rell", "unknown key"),
             ({"limit": "far"}, "limit", "'far'")]
    for data, key, shown in cases:
        with pytest.raises(ConfigError) as e:
            from_dict(Outer, data)
        assert e.value.key == key and shown in str(e.value) and str(e.value).startswith(key + ":"), str(e.value)


def test_missing_keys_take_the_base_and_nested_mappings_merge():
    base = Outer(name="b", inner=Inner(rel=0.2, views=5))
    got = from_dict(Outer, {"inner": {"views": 7}}, base=base)
    assert got.name == "b" and got.inner == Inner(rel=0.2, views=7)
    assert from_dict(Outer, {"inner": {"views": 7}}).inner == Inner(views=7)  # no base: the defaults


def test_validate_prefixes_the_node_path():
    validate(Outer())
    with pytest.raises(ConfigError) as e:
        validate(Outer(inner=Inner(rel=2.0)))
    assert str(e.value) == "inner: rel must be in (0, 1), got 2"


def test_dotted_overrides_are_typed():
    cfg = apply_overrides(Outer(), [("inner.rel", "0.07"), ("size", "[16, 12]"), ("limit", "none"), ("name", "123"),
                                    ("inner.views", "4"), ("flag", "true"), ("tags", "[p, q]"), ("limit", "2e-4")])
    assert cfg == Outer(name="123", size=(16, 12), limit=2e-4, tags=["p", "q"], inner=Inner(rel=0.07, views=4), flag=True)
    assert field_type(Outer(), "inner.views") is int
    for bad in [("inner.viewz", "1"), ("inner.views", "1.5"), ("name.x", "1"), ("flag", "maybe")]:
        with pytest.raises(ConfigError) as e:
            apply_overrides(Outer(), [bad])
        assert e.value.key == bad[0]
    assert parse_value("none", str | None) is None and parse_value("none", str) == "none"


def test_a_bad_file_is_one_line_naming_it(tmp_path):
    (tmp_path / "evil.yaml").write_text("a: !!python/object/apply:os.system ['echo hi']\n")
    (tmp_path / "list.yaml").write_text("- 1\n")
    for name in ("evil.yaml", "list.yaml", "missing.json"):
        with pytest.raises(ConfigError) as e:
            load_file(tmp_path / name)
        assert name in str(e.value) and "\n" not in str(e.value)


def test_model_and_plane_sweep_configs_read_through_it():
    from monoprior.model import config_from_dict, config_to_dict, get_config
    from monoprior.model.geometric import GeometricConfig, geometric_config_from_dict

    lite = get_config("lite")
    assert config_from_dict(config_to_dict(lite)) == lite
    with pytest.raises(ValueError, match=r"model\.num_depth_planes: expected a whole number, got 'many'"):
        config_from_dict({"num_depth_planes": "many"})
    assert geometric_config_from_dict({"min_depth": 1}) == GeometricConfig(min_depth=1.0)
    with pytest.raises(ValueError, match=r"geometric\.zncc_windw: unknown key"):
        geometric_config_from_dict({"zncc_windw": 5})
