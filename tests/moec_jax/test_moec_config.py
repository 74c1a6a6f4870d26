"""MoECConfig: paper defaults, validation, replace, CLI overrides."""

import dataclasses

import pytest

from moec_jax import MoECConfig
from moec_jax.infra.config import apply_overrides


def test_paper_defaults():
    c = MoECConfig()
    # App. A.1 / B.1
    assert c.history_len == 20
    assert c.gamma_merge == 0.05
    # delta / delta_merge follow our encoder's calibration (README, issue #6); the paper's are kept.
    from moec_jax.core.config import PAPER_DELTA_MERGE, PAPER_DELTA_NOVEL
    assert PAPER_DELTA_NOVEL == 0.25 and PAPER_DELTA_MERGE == 0.85
    assert c.delta_novel == 0.78 and c.delta_merge == 0.58
    assert c.consolidate_every == 5000 and c.bc_lr == 1e-4 and c.bc_epochs == 3
    assert c.uncertainty_eps == 1e-6 and c.default_sigma == 1.0
    assert c.embed_dim == 512
    # Table 5
    assert (c.ppo_epochs, c.discount, c.gae_lambda, c.clip_eps) == (3, 0.99, 0.95, 0.2)
    assert (c.ppo_lr, c.vf_coef, c.ent_coef) == (3e-4, 0.5, 0.01)
    assert c.rollout_len == 128
    # Table 5's step limits live with the task step limits of a run (the paper preset) and with
    # PPOConfig.episode_steps, not here: a MoECConfig key that nothing reads does not exist.
    assert not hasattr(c, "step_limit_long") and not hasattr(c, "step_limit_short")
    from experiments.config import PRESETS
    assert (PRESETS["paper"].step_limit_short, PRESETS["paper"].step_limit_long) == (1500, 12000)
    assert c.routing_variant == "softmax" and c.init_from == "base"


def test_frozen_and_hashable():
    c = MoECConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.tau = 1.0
    assert hash(c) == hash(MoECConfig())
    assert c.replace(tau=0.2) != c


@pytest.mark.parametrize("field,value,needle", [
    ("tau", 0.0, "(0.0, inf)"),
    ("tau", -1.0, "(0.0, inf)"),
    ("capacity", 0, "[1, inf)"),
    ("delta_novel", -0.1, "[0.0, 2.0]"),
    ("delta_merge", -0.5, "[0.0, 1.0]"),
    ("gamma_merge", -0.01, "[0.0, 1.0]"),
    ("gamma_route", -0.2, "[0.0, 1.0]"),
    ("gamma_grow", 1.5, "[0.0, 1.0]"),
    ("beta", -0.1, "[0.0, inf)"),
    ("discount", 1.2, "[0.0, 1.0]"),
    ("bc_lr", 0.0, "(0.0, inf)"),
    ("routing_variant", "argmax", "('softmax', 'uncertainty')"),
    ("init_from", "random", "('base', 'best')"),
    ("capacity", 2.5, "expected int"),
    ("tau", float("nan"), "finite"),
])
def test_validation_names_field_value_and_range(field, value, needle):
    with pytest.raises(ValueError) as e:
        MoECConfig(**{field: value})
    msg = str(e.value)
    assert field in msg and repr(value) in msg and needle in msg
    with pytest.raises(ValueError):
        MoECConfig().replace(**{field: value})


def test_int_accepted_for_float_field():
    assert MoECConfig(tau=1).tau == 1.0 and isinstance(MoECConfig(tau=1).tau, float)


def test_overrides_strings_and_mapping():
    c = apply_overrides(MoECConfig(), ["tau=0.2", "capacity=64", "grow_on_fallback=false",
                                       "routing_variant=uncertainty"])
    assert (c.tau, c.capacity, c.grow_on_fallback, c.routing_variant) == (0.2, 64, False, "uncertainty")
    c2 = apply_overrides(c, {"beta": "0", "init_from": "best"})
    assert c2.beta == 0.0 and c2.init_from == "best" and c2.capacity == 64
    assert apply_overrides(MoECConfig(), {"tau": 0.3}).tau == 0.3


def test_overrides_reject_unknown_and_bad():
    with pytest.raises(ValueError, match="valid keys: capacity"):
        apply_overrides(MoECConfig(), ["temperature=0.1"])
    with pytest.raises(ValueError, match="cannot convert to int"):
        apply_overrides(MoECConfig(), ["capacity=lots"])
    with pytest.raises(ValueError, match="key=value"):
        apply_overrides(MoECConfig(), ["tau"])
    with pytest.raises(ValueError, match="tau"):
        apply_overrides(MoECConfig(), ["tau=-3"])
    with pytest.raises(ValueError, match="twice"):
        apply_overrides(MoECConfig(), ["tau=0.2", "tau=0.3"])


def test_numpy_scalars_coerced_to_python():
    import numpy as np
    c = MoECConfig(capacity=np.int64(8), tau=np.float32(0.5), grow_on_fallback=np.bool_(False))
    assert type(c.capacity) is int and type(c.tau) is float and c.grow_on_fallback is False
    assert c == MoECConfig(capacity=8, tau=0.5, grow_on_fallback=False)
    with pytest.raises(ValueError, match="expected bool"):
        MoECConfig(grow_on_fallback=1)
