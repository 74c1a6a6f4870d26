"""The one override mechanism (moec_jax.infra.config): dotted keys into nested dataclasses, type
conversion from hints, closest-name errors, a key given twice, and a JSON round trip."""
from __future__ import annotations

import dataclasses
import json
from typing import Mapping, Optional

import pytest

from moec_jax.infra.config import ConfigError, apply_overrides, from_dict, keys, to_dict


@dataclasses.dataclass(frozen=True)
class Inner:
    rate: float = 0.5
    names: tuple[str, ...] = ("a",)
    budget: Mapping[str, int] = dataclasses.field(default_factory=lambda: {"mine": 10, "kill": 20})

    def __post_init__(self):
        if self.rate < 0:
            raise ValueError(f"rate={self.rate} must be >= 0")


@dataclasses.dataclass(frozen=True)
class Outer:
    trials: int = 1
    flag: bool = False
    label: str = "x"
    limit: Optional[int] = None
    inner: Inner = Inner()


def test_dotted_keys_convert_and_nest():
    c = apply_overrides(Outer(), ["trials=3", "flag=yes", "inner.rate=0.25", "inner.names=p,q",
                                  "inner.budget=kill:5", "limit=7"])
    assert (c.trials, c.flag, c.inner.rate, c.inner.names, c.limit) == (3, True, 0.25, ("p", "q"), 7)
    assert dict(c.inner.budget) == {"mine": 10, "kill": 5}
    assert dict(apply_overrides(Outer(), ["inner.budget=3"]).inner.budget) == {"mine": 3, "kill": 3}
    assert apply_overrides(Outer(), ["inner.names="]).inner.names == ()
    assert apply_overrides(c, ["limit=none"]).limit is None
    assert keys(Outer) == ["trials", "flag", "label", "limit", "inner.rate", "inner.names", "inner.budget"]


@pytest.mark.parametrize("pairs, needle", [
    (["trails=3"], "did you mean trials"),
    (["inner.rat=1"], "inner.rate"),
    (["trials=many"], "cannot convert to int"),
    (["flag=maybe"], "cannot convert to bool"),
    (["inner.rate=-1"], "must be >= 0"),
    (["inner=3"], "is a section"),
    (["trials=1", "trials=2"], "given twice"),
    (["trials"], "key=value"),
    (["inner.budget=dig:3"], "dig"),
])
def test_bad_overrides_name_key_and_value(pairs, needle):
    with pytest.raises(ConfigError, match=needle):
        apply_overrides(Outer(), pairs)


def test_json_round_trip():
    c = apply_overrides(Outer(), ["trials=4", "inner.names=p,q"])
    back = from_dict(Outer, json.loads(json.dumps(to_dict(c))))
    assert back == c and isinstance(back.inner.names, tuple)
    with pytest.raises(ConfigError, match="unknown"):
        from_dict(Outer, {"trials": 1, "nonsense": 2})
