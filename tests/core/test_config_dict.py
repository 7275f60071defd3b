"""The one rule by which configuration dataclasses are read from dictionaries."""

from __future__ import annotations

import json
from dataclasses import dataclass

import pytest

from ogm_infer.backends import SessionConfig
from ogm_infer.config_dict import DictConfig
from ogm_infer.errors import ConfigError, InputError, OGMError
from ogm_infer.features import FarnebackParams
from ogm_infer.geometry import GridSpec
from ogm_infer import StreamConfig


@dataclass(frozen=True)
class Inner(DictConfig):
    size: int = 3
    weights: tuple[float, ...] = (1.0, 2.0)


@dataclass(frozen=True)
class Outer(DictConfig):
    name: str
    inner: Inner = Inner()
    crop: tuple[int, int] | None = None
    enabled: bool = True


def test_round_trip_through_json_with_nesting_tuples_and_optionals():
    cfg = Outer("a", Inner(5, (0.5,)), (64, 32), False)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert d == {"name": "a", "inner": {"size": 5, "weights": [0.5]}, "crop": [64, 32],
                 "enabled": False}
    assert Outer.from_dict(d) == cfg


def test_missing_keys_take_defaults_but_required_ones_are_named():
    assert Outer.from_dict({"name": "b"}) == Outer("b")
    with pytest.raises(ConfigError, match=r"Outer: missing keys \['name'\]"):
        Outer.from_dict({})


@pytest.mark.parametrize("d, message", [
    ({"name": "a", "colour": 1}, r"Outer: unknown keys \['colour'\]"),
    ({"name": "a", "inner": {"size": 3, "depth": 2}}, r"Inner: unknown keys \['depth'\]"),
    ({"name": 3}, r"Outer.name: expected a string"),
    ({"name": "a", "enabled": 1}, r"Outer.enabled: expected true or false"),
    ({"name": "a", "inner": {"size": True}}, r"Inner.size: expected an integer"),
    ({"name": "a", "inner": {"size": 2.5}}, r"Inner.size: expected an integer"),
    ({"name": "a", "inner": {"weights": ["1"]}}, r"Inner.weights\[0\]: expected a number"),
    ({"name": "a", "crop": [64]}, r"Outer.crop: expected 2 values"),
    ("not a mapping", r"Outer: expected a mapping"),
])
def test_one_strictness_rule(d, message):
    with pytest.raises(ConfigError, match=message):
        Outer.from_dict(d)


def test_integral_floats_are_integers_and_ints_are_floats():
    assert Inner.from_dict({"size": 4.0, "weights": [1, 2]}) == Inner(4, (1.0, 2.0))


def test_the_package_configs_follow_the_rule_and_errors_share_one_root():
    for cls in (GridSpec, FarnebackParams, SessionConfig, StreamConfig):
        assert cls.from_dict(cls().to_dict()) == cls()
        with pytest.raises(ConfigError, match="unknown keys"):
            cls.from_dict({"bogus": 1})
    with pytest.raises(ConfigError, match="mode must be one of"):   # the class's own checks
        StreamConfig.from_dict({"mode": "fastest"})
    assert issubclass(ConfigError, InputError) and issubclass(InputError, OGMError)
    assert issubclass(ConfigError, ValueError)
