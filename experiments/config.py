"""Typed, validated run configuration with presets and ``key=value`` overrides.

Presets (``python -m experiments.run --preset NAME``):

* ``default`` -- one task of every group, 6 trials, 2 adaptation rounds, the
  symbolic context encoder and long tasks capped at 3000 steps: about 10 minutes on a
  2-core CPU (the caps are this preset's deviations from Table 5, for CPU time).
* ``paper`` -- the full protocol: all 77 tasks, 10 trials, the clip encoder, Table 5's
  step limits, every baseline, ablation and study.
* ``smoke`` -- two subgoal tasks, tiny budgets: a plumbing check in about a minute.
* ``random`` -- the random agent (uniform over valid actions) on all tasks.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from envs import content, tasks as task_lib
from envs.types import StaticEnvParams
from moec_jax.adapt.pipeline import PipelineConfig
from moec_jax.core.config import CALIBRATED_THRESHOLDS, MoECConfig
from moec_jax.nets.encoder import ENCODERS

AGENTS = ("moec", "random")
BASELINES = ("full_ft",)  # the frozen base controller always runs
ABLATIONS = ("groups", "memory_size", "no_merge", "llm_judge")
STUDIES = ("sequential", "head_vs_full", "spread")
JUDGES = ("rule", "llm")
MEMORY_FRACTIONS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)  # Fig. 3

DEFAULT_TASKS = ("wooden_pickaxe", "stone_pickaxe", "iron_pickaxe", "redstone_torch", "gold_ingot", "diamond_pickaxe",
                 "iron_helmet", "yellow_dye", "cooked_beef", "wheat_seeds")


@dataclass(frozen=True)
class RunConfig:
    """What ``python -m experiments.run`` does.

    agent: ``moec`` (base controller + adaptation + evaluation) or ``random``.
    tasks: task selectors (``all``, a group name, or task names); trials: evaluation worlds
    per task (adaptation rounds use the same tasks and count on their own seeds); seed.
    backbone / encoder_ckpt: shipped checkpoints; encoder: ``symbolic`` or ``clip``.
    adapt_rounds: adaptation episodes over all tasks; ppo_envs / ppo_updates: each new
    expert's head-only PPO (H = 128, Table 5); ppo_episode_steps: each PPO episode starts at
    the saved failure state C_fail and is capped at this many steps (our reading of Sec. 3.3,
    "resumes from the failure point, and runs for a capped horizon H": H = 128, so every
    update restarts every world from C_fail); max_new_experts per round.
    step_limit_short / step_limit_long: task step limits (Table 5: 1500 / 12000).
    baselines / ablations / studies: what else runs (see BASELINES, ABLATIONS, STUDIES).
    moec: MoECConfig overrides ``key=value`` (``--set moec.tau=0.2`` also works); the
    novelty / merge thresholds default to the calibration of the chosen encoder.
    judge: ``rule`` or ``llm`` (endpoint from ``MOEC_LLM_*``); failure_budget / failure_window:
    when > 0, one timeout and no-progress window for every verb (App. A.3; 0 keeps
    ``moec_jax.control.failure``'s per-verb defaults); chunk: controller steps
    per jitted call; log_dir: where scalars go as JSONL + TensorBoard events (``moec_jax.infra.metrics``;
    empty: ``runs/<name>/logs``); devices: split the world batch of episodes and PPO runs over this
    many devices (``moec_jax.infra.sharding``; 1 = a one-device mesh, the same code); world_size / world_height: the random agent's worlds only (MoEC
    runs in the backbone's world).
    """

    name: str = "default"
    agent: str = "moec"
    tasks: tuple[str, ...] = DEFAULT_TASKS
    trials: int = 6
    seed: int = 0
    chunk: int = 250
    backbone: str = "checkpoints/backbone"
    encoder_ckpt: str = "checkpoints/encoder"
    encoder: str = "symbolic"
    adapt_rounds: int = 2
    ppo_envs: int = 16
    ppo_updates: int = 8
    ppo_episode_steps: int = 128
    max_new_experts: int = 8
    capacity: int = 256
    step_limit_short: int = 1500
    step_limit_long: int = 3000
    baselines: tuple[str, ...] = ("full_ft",)
    ablations: tuple[str, ...] = ()
    studies: tuple[str, ...] = ()
    moec: tuple[str, ...] = ()
    judge: str = "rule"
    failure_budget: int = 0
    failure_window: int = 0
    log_dir: str = ""
    devices: int = 1
    world_size: int = StaticEnvParams.size
    world_height: int = StaticEnvParams.height
    out_root: str = "runs"

    def __post_init__(self):
        for f, allowed in (("agent", AGENTS), ("encoder", ENCODERS), ("judge", JUDGES)):
            if getattr(self, f) not in allowed:
                raise ValueError(f"{f}={getattr(self, f)!r} is not one of {allowed}")
        for f, allowed in (("baselines", BASELINES), ("ablations", ABLATIONS), ("studies", STUDIES)):
            for v in getattr(self, f):
                if v not in allowed:
                    raise ValueError(f"{f}: {v!r} is not one of {allowed}")
        for f, lo in (("trials", 1), ("chunk", 1), ("world_size", 8), ("world_height", 16), ("adapt_rounds", 0),
                      ("ppo_envs", 1), ("ppo_updates", 1), ("ppo_episode_steps", 1),
                      ("max_new_experts", 1), ("capacity", 2),
                      ("step_limit_short", 1), ("step_limit_long", 1),
                      ("failure_budget", 0), ("failure_window", 0), ("devices", 1)):
            if getattr(self, f) < lo:
                raise ValueError(f"{f}={getattr(self, f)} must be >= {lo}")
        if not self.name or "/" in self.name:
            raise ValueError(f"name={self.name!r} must be a non-empty directory name")
        for sel in self.tasks:
            task_lib.tasks_in(sel)  # raises with the closest valid names
        self.moec_config()  # validates the overrides

    def task_names(self) -> list[str]:
        seen = []
        for sel in self.tasks:
            for t in task_lib.tasks_in(sel):
                if t.name not in seen:
                    seen.append(t.name)
        return seen

    def moec_config(self) -> MoECConfig:
        """MoECConfig: paper defaults, the encoder's calibrated thresholds, then ``moec`` overrides."""
        novel, merge = CALIBRATED_THRESHOLDS[self.encoder]
        base = MoECConfig(capacity=self.capacity, delta_novel=novel, delta_merge=merge)
        return MoECConfig.from_overrides(list(self.moec), base=base)

    def failure_config(self):
        from moec_jax.control.failure import FailureConfig
        if self.failure_budget or self.failure_window:
            return FailureConfig.uniform(self.failure_budget or 1500, self.failure_window or 200)
        return FailureConfig()

    def pipeline_config(self):
        """The :class:`moec_jax.adapt.PipelineConfig` of this run."""
        return PipelineConfig(moec=self.moec_config(), encoder=self.encoder, chunk=self.chunk,
                              ppo_envs=self.ppo_envs, ppo_updates=self.ppo_updates,
                              ppo_episode_steps=self.ppo_episode_steps, max_new_experts=self.max_new_experts,
                              judge=self.judge, failure=self.failure_config())

    def static_params(self) -> StaticEnvParams:
        sea = max(4, round(self.world_height * StaticEnvParams.sea_level / StaticEnvParams.height))
        return StaticEnvParams(size=self.world_size, height=self.world_height, sea_level=sea)


PRESETS = {
    "default": RunConfig(),
    "smoke": RunConfig(name="smoke", tasks=("dirt", "wheat_seeds"), trials=2, adapt_rounds=1, chunk=100,
                       ppo_envs=8, ppo_updates=2, max_new_experts=2, step_limit_short=300, step_limit_long=300,
                       baselines=()),
    "paper": RunConfig(name="paper", tasks=("all",), trials=10, encoder="clip", adapt_rounds=3,
                       step_limit_long=12000, ablations=("groups", "memory_size", "no_merge", "llm_judge"),
                       studies=STUDIES),
    "random": RunConfig(name="random", agent="random", tasks=("all",), trials=2, chunk=500),
}


def preset(name: str) -> RunConfig:
    if name not in PRESETS:
        raise content.unknown_name_error("preset", name, PRESETS)
    return PRESETS[name]


def load_run_config(run_dir) -> RunConfig:
    """The RunConfig saved in ``run_dir/config.json`` (name and out_root from the path)."""
    import json
    from pathlib import Path
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise ValueError(f"{str(run_dir)!r} is not a run directory (no config.json)")
    saved = json.loads(path.read_text())
    saved = {k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()}
    saved.update(out_root=str(Path(run_dir).parent), name=Path(run_dir).name)
    try:
        return RunConfig(**saved)
    except TypeError as e:
        raise ValueError(f"{str(path)!r} is not a valid RunConfig ({e})") from e


def apply_overrides(cfg: RunConfig, pairs: list[str]) -> RunConfig:
    """Apply ``key=value`` strings, converting to each field's type; unknown keys fail.
    ``moec.KEY=VALUE`` adds a MoECConfig override (validated with the rest)."""
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    updates = {}
    moec = list(cfg.moec)
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"--set {pair!r}: expected key=value")
        k, v = pair.split("=", 1)
        if k.startswith("moec."):
            moec.append(f"{k[5:]}={v}")
            continue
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
    if "moec" in updates:
        moec = list(updates.pop("moec")) + moec[len(cfg.moec):]
    return dataclasses.replace(cfg, **updates, moec=tuple(moec))
