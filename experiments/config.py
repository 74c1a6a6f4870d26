"""Typed, validated run configuration with presets and ``key=value`` overrides."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from envs import content, tasks as task_lib
from envs.types import StaticEnvParams

AGENTS = ("random",)


@dataclass(frozen=True)
class RunConfig:
    """What ``python -m experiments.run`` does.

    agent: which controller plays (only ``random`` exists until the MoEC pipeline lands).
    tasks: task selectors (``all``, a group name, or task names).
    trials: worlds per task; seed: base PRNG seed; chunk: steps per jitted scan call.
    world_size / world_height: StaticEnvParams of the evaluation worlds.
    """

    name: str = "default"
    agent: str = "random"
    tasks: tuple[str, ...] = ("all",)
    trials: int = 2
    seed: int = 0
    chunk: int = 500
    world_size: int = StaticEnvParams.size
    world_height: int = StaticEnvParams.height
    out_root: str = "runs"

    def __post_init__(self):
        if self.agent not in AGENTS:
            raise ValueError(f"agent={self.agent!r} is not one of {AGENTS}")
        for f, lo in (("trials", 1), ("chunk", 1), ("world_size", 8), ("world_height", 16)):
            if getattr(self, f) < lo:
                raise ValueError(f"{f}={getattr(self, f)} must be >= {lo}")
        for sel in self.tasks:
            task_lib.tasks_in(sel)  # raises with the closest valid names

    def task_names(self) -> list[str]:
        seen = []
        for sel in self.tasks:
            for t in task_lib.tasks_in(sel):
                if t.name not in seen:
                    seen.append(t.name)
        return seen

    def static_params(self) -> StaticEnvParams:
        sea = max(4, round(self.world_height * StaticEnvParams.sea_level / StaticEnvParams.height))
        return StaticEnvParams(size=self.world_size, height=self.world_height, sea_level=sea)


PRESETS = {
    "default": RunConfig(),
    "smoke": RunConfig(name="smoke", tasks=("Subgoal",), trials=2, chunk=250),
    "paper": RunConfig(name="paper", tasks=("all",), trials=10),
}


def preset(name: str) -> RunConfig:
    if name not in PRESETS:
        raise content.unknown_name_error("preset", name, PRESETS)
    return PRESETS[name]


def apply_overrides(cfg: RunConfig, pairs: list[str]) -> RunConfig:
    """Apply ``key=value`` strings, converting to each field's type; unknown keys fail."""
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    updates = {}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"--set {pair!r}: expected key=value")
        k, v = pair.split("=", 1)
        if k not in fields:
            raise content.unknown_name_error("config key", k, fields)
        cur = getattr(cfg, k)
        try:
            if isinstance(cur, tuple):
                updates[k] = tuple(x for x in v.split(",") if x)
            elif isinstance(cur, bool):
                updates[k] = v.lower() in ("1", "true", "yes")
            else:
                updates[k] = type(cur)(v)
        except ValueError as e:
            raise ValueError(f"--set {k}={v!r}: not a valid {type(cur).__name__}") from e
    return dataclasses.replace(cfg, **updates)
