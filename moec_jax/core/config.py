"""MoEC hyperparameters as one typed, frozen, validated config.

Every number the paper gives is a default here (App. A.1, A.3, A.4, B.1,
Table 5). Numbers the paper leaves open are marked ``# not in paper`` and
chosen as stated in the field comments.

The paper writes gamma for three different thresholds; they are separate
fields here:

* ``gamma_route``  -- fallback to the base head when max_k s_k < gamma
  (Sec. 3.2, below Eq. 7; s_k from Eq. 5).
* ``gamma_grow``   -- low routing confidence gate, max_k alpha_k < gamma
  (Eq. 9).
* ``gamma_merge``  -- success-rate tolerance |s_i - s_j| < gamma for merging
  (Eq. 14 / Eq. 23, value 0.05 from App. A.4 / B.1).

The PPO discount (Table 5 "gamma 0.99") is ``discount``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from typing import Any

import numpy as np

SIGMA_ZERO_MEAN = ("half_count", "paper")
ROUTING_VARIANTS = ("softmax", "uncertainty")
INIT_FROM = ("base", "best")


PAPER_DELTA_NOVEL = 0.25  # App. A.3 / B.1
PAPER_DELTA_MERGE = 0.85  # App. B.1

# (delta_novel, delta_merge) measured per context encoder by `python -m experiments.build.calibrate_encoder`
# (benchmarks/results/encoder_calibration.json, "recommended"); the MoECConfig defaults are the clip
# encoder's, the encoder that plays MineCLIP's role.
CALIBRATED_THRESHOLDS = {"clip": (0.783, 0.581), "symbolic": (0.917, 0.877)}
# (delta_novel, delta_merge) calibrated on *failure contexts* (issue #17) by
# `python -m experiments.analysis.expert_curves --calibrate-only [--set adapt.encoder=clip]`
# (benchmarks/results/failure_thresholds.json): over the same-subgoal pairs of the control failures of the
# default preset's base episode, delta_novel = 1 - the median key cosine, delta_merge = 1 - delta_novel +
# 0.10 (the paper's margin between its gates, 0.85 - (1 - 0.25)), so that experts admitted as novel can merge
# once their mean keys move closer.  The clip calibration above separates contexts of generated clips,
# whose same-context pairs are closer than an expert's routed contexts ever get: no run merged with it.
FAILURE_THRESHOLDS = {"clip": (0.522, 0.578), "symbolic": (0.489, 0.611)}


@dataclasses.dataclass(frozen=True)
class MoECConfig:
    """All MoEC hyperparameters. Frozen and hashable, so it can be a static jit arg.

    Construct with keyword overrides, ``cfg.replace(**kw)`` or from ``key=value`` strings with
    :func:`moec_jax.infra.config.apply_overrides`; every construction is
    validated and a bad value raises ``ValueError`` naming field, value and
    allowed range.
    """

    # --- expert memory (Eq. 2) -------------------------------------------
    capacity: int = 256  # K_max; not in paper (memory is unbounded there)
    embed_dim: int = 512  # D, MineCLIP embedding size (App. A.2 / A.3)
    history_len: int = 20  # N, FIFO window of recent episodes (App. A.1)
    context_window: int = 16  # K_o frames averaged for merge keys (Eq. 23); not in paper

    # --- routing (Eq. 3-7, 18) -------------------------------------------
    tau: float = 0.1  # softmax temperature (Eq. 6); not in paper
    beta: float = 0.1  # uncertainty penalty weight (Eq. 5), paper: beta >= 0; value not in paper
    routing_variant: str = "softmax"  # 'softmax' (Eq. 6) | 'uncertainty' (Eq. 18)
    gamma_route: float = 0.5  # fallback if max s_k < gamma_route (Sec. 3.2); not in paper
    uncertainty_eps: float = 1e-6  # epsilon of Eq. 17 (App. A.1)
    default_sigma: float = 1.0  # sigma for experts without history (App. A.1)
    # Eq. 17 on 0/1 returns gives an expert that never succeeded sigma = eps / eps = 1, below that of
    # one at 5 % success (4.36); 'half_count' (ours, a documented deviation) scores an all-zero
    # history as half a success in n episodes instead; 'paper' keeps Eq. 17 literally.
    sigma_zero_mean: str = "half_count"

    # --- growth (Eq. 9-10, 21-22) ----------------------------------------
    gamma_grow: float = 0.5  # low-confidence gate max alpha_k < gamma_grow (Eq. 9); not in paper
    # Novelty: cosine distance > delta (Eq. 22, App. A.3 / B.1).  Paper: 0.25 (PAPER_DELTA_NOVEL);
    # our default follows `python -m experiments.build.calibrate_encoder` for our clip encoder
    # (benchmarks/results/encoder_calibration.json: the separating threshold is 0.78, where
    # 0.25 separates same from different contexts with balanced accuracy 0.57 only).
    delta_novel: float = 0.78
    grow_on_fallback: bool = True  # also count a base-head fallback as low confidence; see growth.py
    init_from: str = "base"  # new head from 'base' head or 'best' candidate (Sec. 3.3)

    # --- consolidation (Eq. 14-15, 23-24) --------------------------------
    # Merge: cosine of mean keys > delta_merge (Eq. 23, App. B.1).  Paper: 0.85 (PAPER_DELTA_MERGE);
    # ours from the same calibration (95th percentile of different-context mean-key cosines,
    # kept above 1 - delta_novel): at 0.85 only 45% of same-context key pairs would merge.
    delta_merge: float = 0.58
    gamma_merge: float = 0.05  # |s_i - s_j| < gamma_merge (Eq. 23, App. B.1)
    consolidate_every: int = 5000  # T_c environment steps (App. A.4 / B.1)
    bc_lr: float = 1e-4  # behaviour-cloning refinement lr (App. A.4 / B.1)
    bc_epochs: int = 3  # E (App. A.4 / B.1)
    bc_minibatch_size: int = 64  # not in paper

    # --- PPO for expert adaptation (Table 5, App. A.3) -------------------
    ppo_epochs: int = 3
    discount: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    ppo_lr: float = 3e-4
    vf_coef: float = 0.5
    ent_coef: float = 0.01
    rollout_len: int = 128  # H

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _coerce(f.name, getattr(self, f.name), hints[f.name]))
        for name, (lo, lo_open, hi, hi_open) in _RANGES.items():
            _check_range(name, getattr(self, name), lo, lo_open, hi, hi_open)
        _check_choice("routing_variant", self.routing_variant, ROUTING_VARIANTS)
        _check_choice("sigma_zero_mean", self.sigma_zero_mean, SIGMA_ZERO_MEAN)
        _check_choice("init_from", self.init_from, INIT_FROM)

    def replace(self, **changes: Any) -> "MoECConfig":
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))


# name -> (low, low_open, high, high_open); None means unbounded.
_RANGES: dict[str, tuple[Any, bool, Any, bool]] = {
    "capacity": (1, False, None, False),
    "embed_dim": (1, False, None, False),
    "history_len": (1, False, None, False),
    "context_window": (1, False, None, False),
    "tau": (0.0, True, None, False),
    "beta": (0.0, False, None, False),
    "gamma_route": (0.0, False, 1.0, False),  # on the cosine scale; thresholds are non-negative
    "uncertainty_eps": (0.0, True, None, False),
    "default_sigma": (0.0, True, None, False),
    "gamma_grow": (0.0, False, 1.0, False),
    "delta_novel": (0.0, False, 2.0, False),
    "delta_merge": (0.0, False, 1.0, False),
    "gamma_merge": (0.0, False, 1.0, False),
    "consolidate_every": (1, False, None, False),
    "bc_lr": (0.0, True, None, False),
    "bc_epochs": (1, False, None, False),
    "bc_minibatch_size": (1, False, None, False),
    "ppo_epochs": (1, False, None, False),
    "discount": (0.0, False, 1.0, False),
    "gae_lambda": (0.0, False, 1.0, False),
    "clip_eps": (0.0, True, None, False),
    "ppo_lr": (0.0, True, None, False),
    "vf_coef": (0.0, False, None, False),
    "ent_coef": (0.0, False, None, False),
    "rollout_len": (1, False, None, False),
}


def _coerce(name: str, value: Any, kind: type) -> Any:
    """Check the type and return a plain Python value (numpy scalars accepted)."""
    is_bool = isinstance(value, (bool, np.bool_))
    if kind is bool:
        ok = is_bool
    elif kind is int:
        ok = isinstance(value, numbers.Integral) and not is_bool
    elif kind is float:
        ok = isinstance(value, numbers.Real) and not is_bool
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise ValueError(f"MoECConfig.{name}={value!r}: expected {kind.__name__}")
    value = kind(value)
    if kind is float and not math.isfinite(value):
        raise ValueError(f"MoECConfig.{name}={value!r}: must be finite")
    return value


def _range_text(lo, lo_open, hi, hi_open) -> str:
    left = "(" if lo_open or lo is None else "["
    right = ")" if hi_open or hi is None else "]"
    lo_s = "-inf" if lo is None else repr(lo)
    hi_s = "inf" if hi is None else repr(hi)
    return f"{left}{lo_s}, {hi_s}{right}"


def _check_range(name, value, lo, lo_open, hi, hi_open) -> None:
    bad = (lo is not None and (value <= lo if lo_open else value < lo)) or (
        hi is not None and (value >= hi if hi_open else value > hi))
    if bad:
        raise ValueError(
            f"MoECConfig.{name}={value!r} out of range; allowed {_range_text(lo, lo_open, hi, hi_open)}")


def _check_choice(name, value, allowed) -> None:
    if value not in allowed:
        raise ValueError(f"MoECConfig.{name}={value!r}; allowed one of {allowed}")
