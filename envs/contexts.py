"""Contexts as data: where and when a task's world is played, applied to any task.

The paper's premise is a frozen controller that is fragile when the context moves away from what it was
trained on.  A :class:`Context` is a small record of what VoxelCraft lets us move: the biome distribution,
the time of day at reset, the hostile spawn rate, the ore abundance and extra mobs; ``None`` keeps the
task's own value.  ``envs.tasks.task_params(task, context="night_taiga")`` applies one to any task.

``source`` is the task's own world as the 73 + 4 tasks define it (plains / forest / flower_forest, a day
start, the usual spawn rates and ores): exactly the worlds the shipped base controller's demonstrations
and DAgger rounds were played in (``moec_jax.scripted.dagger.task_worlds``: ``task_params(name)`` with
the defaults below), so a context that changes any of these is one the base has not been trained in.
Day and night: a day is ``day_length`` = 2400 steps, the first ``day_fraction`` = 0.625 of it daylight
(1500 steps); a night start (``start_time`` = 1500) makes the first 900 steps dark.  The base has seen
dark steps only late in its 2000-step DAgger episodes, never at a start.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from envs import content
from envs.types import BIOMES

DAY_START, NIGHT_START = 0, 1500  # EnvParams.start_time: dawn, and dusk (day_fraction 0.625 of 2400 steps)
HOSTILE_RATE = 0.02  # EnvParams.default().hostile_spawn_rate: per-step attempt in the dark
ORE_ABUNDANCE = 1.0


@dataclass(frozen=True)
class Context:
    """One named context.  ``biomes``: biome -> weight (None: the task's own preference); ``start_time``:
    time of day at reset in steps (None: the task's, a day start); ``hostile_spawn_rate``: per-step
    probability of a hostile spawn attempt in the dark (None: 0.02); ``ore_abundance``: multiplier on ore
    vein counts (None: 1.0); ``mobs``: mob -> count spawned at reset on top of the task's own; ``why``:
    what it moves, in one line."""

    name: str
    why: str
    biomes: dict | None = None
    start_time: int | None = None
    hostile_spawn_rate: float | None = None
    ore_abundance: float | None = None
    mobs: dict = field(default_factory=dict)

    def __post_init__(self):
        for b in (self.biomes or {}):
            if b not in BIOMES:
                raise content.unknown_name_error("biome", b, BIOMES)
        if self.biomes is not None and not sum(self.biomes.values()) > 0:
            raise ValueError(f"context {self.name!r}: biome distribution {self.biomes} has no mass")
        if self.start_time is not None and not 0 <= self.start_time < 2400:
            raise ValueError(f"context {self.name!r}: start_time={self.start_time} must be in [0, 2400)")
        if self.hostile_spawn_rate is not None and not 0.0 <= self.hostile_spawn_rate <= 1.0:
            raise ValueError(f"context {self.name!r}: hostile_spawn_rate={self.hostile_spawn_rate} must be in [0, 1]")
        if self.ore_abundance is not None and not self.ore_abundance > 0:
            raise ValueError(f"context {self.name!r}: ore_abundance={self.ore_abundance} must be > 0")
        for m in self.mobs:
            content.mob_id(m)

    @property
    def is_source(self) -> bool:
        """Nothing moved: the task's own world."""
        return (self.biomes, self.start_time, self.hostile_spawn_rate, self.ore_abundance, self.mobs) == (
            None, None, None, None, {})


_TABLE = (
    Context("source", "the task's own world: its biomes, a day start, the usual spawn rates and ores"),
    Context("plains", "plains only (a source biome)", biomes={"plains": 1.0}),
    Context("forest", "forest only (a source biome)", biomes={"forest": 1.0}),
    Context("flower_forest", "flower forest only (a source biome)", biomes={"flower_forest": 1.0}),
    Context("taiga", "snowy spruce forest: other blocks, wood and light than any training world", biomes={"taiga": 1.0}),
    Context("mountains", "stone hills with few trees: long searches and climbs", biomes={"mountains": 1.0}),
    Context("desert", "sand without trees: no wood task is solvable (kept out of any split)", biomes={"desert": 1.0}),
    Context("night", "the task's biomes, started at dusk: 900 dark steps with hostile mobs first",
            start_time=NIGHT_START),
    Context("hostile_night", "a night start with four times the hostile spawn rate", start_time=NIGHT_START,
            hostile_spawn_rate=4 * HOSTILE_RATE),
    Context("night_taiga", "taiga started at dusk", biomes={"taiga": 1.0}, start_time=NIGHT_START),
    Context("night_mountains", "mountains started at dusk", biomes={"mountains": 1.0}, start_time=NIGHT_START),
    Context("scarce_ores", "half the ore veins (the symbolic key cannot see ores before they are found)",
            ore_abundance=0.5),
)
CONTEXTS: dict[str, Context] = {c.name: c for c in _TABLE}
NAMES = tuple(CONTEXTS)


def get_context(name) -> Context:
    """The context called ``name`` (a :class:`Context` passes through); a clear error with the closest
    valid names otherwise."""
    if isinstance(name, Context):
        return name
    if not isinstance(name, str) or name not in CONTEXTS:
        raise content.unknown_name_error("context", str(name), NAMES)
    return CONTEXTS[name]


def table_markdown() -> str:
    """The contexts as one Markdown table (what each moves, and why it is in the table)."""
    rows = ["| context | biomes | start time | hostile spawn rate | ore abundance | extra mobs | what it moves |",
            "|---|---|---:|---:|---:|---|---|"]
    for c in _TABLE:
        biomes = ", ".join(f"{b} {w:g}" for b, w in c.biomes.items()) if c.biomes else "the task's"
        rows.append(f"| `{c.name}` | {biomes} | {DAY_START if c.start_time is None else c.start_time} | "
                    f"{HOSTILE_RATE if c.hostile_spawn_rate is None else c.hostile_spawn_rate:g} | "
                    f"{ORE_ABUNDANCE if c.ore_abundance is None else c.ore_abundance:g} | "
                    f"{', '.join(f'{m} {n}' for m, n in c.mobs.items()) or '-'} | {c.why} |")
    return "\n".join(rows)
