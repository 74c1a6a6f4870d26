"""Named pytrees of VoxelCraft: static and dynamic parameters, state, observation, timestep.

Coordinates: the voxel grid is ``blocks[x, y, z]`` (``y`` is up) and includes a
padding border of ``pad`` cells on every horizontal side (``border`` blocks) and
``pad_y`` cells below (bedrock) and above (air), so that the observation window is
an exact ``dynamic_slice`` everywhere.  Agent and mob positions are in array
coordinates; the in-world height is ``y - pad_y``.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from envs import actions, content

BIOMES = ("plains", "forest", "flower_forest", "desert", "taiga", "mountains")
BIOME = {b: i for i, b in enumerate(BIOMES)}
NUM_BIOMES = len(BIOMES)


@dataclass(frozen=True)
class StaticEnvParams:
    """Shape-determining parameters (hashable; changing one recompiles).

    Defaults were chosen by ``python -m benchmarks.env_throughput`` (see README): a
    32 x 32 world, 40 blocks high, with sea level at 20 (Minecraft's 63 scaled by
    20/63, so ore bands scale by the same factor).
    """

    size: int = 32  # horizontal extent (x and z)
    height: int = 40  # vertical extent (y), bedrock at y = 0
    sea_level: int = 20
    obs_radius: int = 4  # horizontal half-width of the local window (9 x 9)
    obs_half_height: int = 3  # vertical half-height of the window (7)
    mob_capacity: int = 12
    reach: int = 2  # crafting table / furnace within this Chebyshev distance counts as "in reach"

    def __post_init__(self):
        checks = {
            "size": (self.size, 8, 256), "height": (self.height, 16, 128),
            "obs_radius": (self.obs_radius, 1, 16), "obs_half_height": (self.obs_half_height, 1, 16),
            "mob_capacity": (self.mob_capacity, 1, 256), "reach": (self.reach, 1, 8),
        }
        for name, (v, lo, hi) in checks.items():
            if not (isinstance(v, int) and lo <= v <= hi):
                raise ValueError(f"StaticEnvParams.{name}={v!r} must be an int in [{lo}, {hi}]")
        if not 4 <= self.sea_level <= self.height - 8:
            raise ValueError(f"StaticEnvParams.sea_level={self.sea_level} must be in [4, height-8={self.height - 8}]")
        if self.reach > self.obs_radius or self.reach > self.obs_half_height - 1:
            raise ValueError(f"StaticEnvParams.reach={self.reach} must be <= obs_radius={self.obs_radius} "
                             f"and <= obs_half_height - 1={self.obs_half_height - 1} (the head's reach must fit the window)")

    @property
    def pad(self) -> int:
        return self.obs_radius + 1

    @property
    def pad_y(self) -> int:
        return self.obs_half_height + 1

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.size + 2 * self.pad, self.height + 2 * self.pad_y, self.size + 2 * self.pad)

    @property
    def y_scale(self) -> float:
        """World-height scale relative to Minecraft 1.16 (sea level 63)."""
        return self.sea_level / 63.0

    @property
    def window(self) -> tuple[int, int, int]:
        r, h = self.obs_radius, self.obs_half_height
        return (2 * r + 1, 2 * h + 1, 2 * r + 1)


@struct.dataclass
class EnvParams:
    """Dynamic parameters (traced; may differ per world under ``vmap``).

    Attributes:
      biome_probs: ``[NUM_BIOMES]`` f32, distribution the world's biome is drawn from.
      init_inventory: ``[NUM_ITEMS]`` i32, the task's initial inventory.
      target_tag: i32 tag id of the task's success item; ``target_count`` i32 how many.
      require_equip: bool, the target must also be equipped (Armor tasks).
      max_steps: i32 step limit (Table 5: 1500 short, 12000 long).
      task_mobs: ``[NUM_MOB_TYPES]`` i32 extra mobs spawned at reset (JARVIS summons).
      hostile_spawn_rate: f32 per-step probability of a hostile spawn attempt in the dark.
      day_length: i32 steps per day; ``day_fraction`` f32 share of it that is daylight.
      start_time: i32 time of day at reset.
      ore_abundance: f32 multiplier on ore vein counts.
    """

    biome_probs: jax.Array
    init_inventory: jax.Array
    target_tag: jax.Array
    target_count: jax.Array
    require_equip: jax.Array
    max_steps: jax.Array
    task_mobs: jax.Array
    hostile_spawn_rate: jax.Array
    day_length: jax.Array
    day_fraction: jax.Array
    start_time: jax.Array
    ore_abundance: jax.Array

    @classmethod
    def default(cls) -> "EnvParams":
        probs = jnp.zeros((NUM_BIOMES,), jnp.float32).at[jnp.array([0, 1])].set(0.5)
        return cls(
            biome_probs=probs,
            init_inventory=jnp.zeros((content.NUM_ITEMS,), jnp.int32),
            target_tag=jnp.int32(content.tag_id("logs")),
            target_count=jnp.int32(1),
            require_equip=jnp.bool_(False),
            max_steps=jnp.int32(1500),
            task_mobs=jnp.zeros((content.NUM_MOB_TYPES,), jnp.int32),
            hostile_spawn_rate=jnp.float32(0.02),
            day_length=jnp.int32(2400),
            day_fraction=jnp.float32(0.625),
            start_time=jnp.int32(0),
            ore_abundance=jnp.float32(1.0),
        )


@struct.dataclass
class Mobs:
    """Fixed-capacity mob table (``M = mob_capacity``); ``kind == 0`` is an empty slot.

    kind ``[M]`` i32, pos ``[M, 3]`` i32 (x, y, z), health ``[M]`` f32,
    sheared ``[M]`` bool, cooldown ``[M]`` i32 steps until the next melee hit.
    """

    kind: jax.Array
    pos: jax.Array
    health: jax.Array
    sheared: jax.Array
    cooldown: jax.Array


@struct.dataclass
class EnvState:
    """Full state of one world (privileged: the teacher may read all of it)."""

    blocks: jax.Array  # [X, Y, Z] uint8 block ids (padded grid)
    heightmap: jax.Array  # [X, Z] i32, 1 + highest opaque y of each column (sky light below it is 0)
    pos: jax.Array  # [3] i32 agent feet cell (x, y, z); the head is at y + 1
    yaw: jax.Array  # i32 in {0: +x, 1: +z, 2: -x, 3: -z}
    pitch: jax.Array  # i32 in {0: up, 1: level, 2: down}
    health: jax.Array  # f32 in [0, 20]
    inventory: jax.Array  # [NUM_ITEMS] i32 counts, never negative
    equipped: jax.Array  # [3] i32 item ids in (head, feet, offhand); 0 = empty
    fuel_credit: jax.Array  # f32 items that can still be smelted with fuel already burnt
    mine_target: jax.Array  # [3] i32 cell being mined; mine_hits i32 attacks so far
    mine_hits: jax.Array
    airborne: jax.Array  # i32 steps left before gravity applies (jump)
    fall_dist: jax.Array  # i32 blocks fallen since last on ground
    mobs: Mobs
    time: jax.Array  # i32 time of day in [0, day_length)
    step: jax.Array  # i32 steps in this episode
    biome: jax.Array  # i32 biome id
    kills: jax.Array  # [NUM_MOB_TYPES] i32 kills this episode
    placed: jax.Array  # [len(PLACEABLE)] i32 blocks placed this episode
    success: jax.Array  # bool, the task's success condition has held at some step


@struct.dataclass
class Observation:
    """Egocentric symbolic observation.

    blocks ``[2r+1, 2h+1, 2r+1]`` uint8 block ids around the agent's feet, rotated so
    that axis 0 points forward (yaw) and axis 2 to the right; mob_kind ``[M]`` i32
    (0 = none or out of the window), mob_rel ``[M, 3]`` f32 egocentric offsets
    (forward, up, right), mob_health ``[M]`` f32 fraction; inventory ``[I]`` i32;
    equipped ``[3]`` i32; agent ``[NUM_AGENT_FEATURES]`` f32; action_mask ``[A]`` bool.
    """

    blocks: jax.Array
    mob_kind: jax.Array
    mob_rel: jax.Array
    mob_health: jax.Array
    inventory: jax.Array
    equipped: jax.Array
    agent: jax.Array
    action_mask: jax.Array


AGENT_FEATURES = (
    "health", "yaw_0", "yaw_1", "yaw_2", "yaw_3", "pitch_up", "pitch_level", "pitch_down",
    "height", "depth_below_surface", "light", "time_sin", "time_cos", "is_day",
    "in_water", "in_lava", "airborne", "fuel_credit", "table_in_reach", "furnace_in_reach",
)
NUM_AGENT_FEATURES = len(AGENT_FEATURES)


@struct.dataclass
class TimeStep:
    """What ``reset`` and ``step`` return besides the state.

    reward f32 (sparse: 1 on the step the task succeeds), terminated bool (death or
    success), truncated bool (step limit), success bool (task solved this episode).
    """

    observation: Observation
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    success: jax.Array

    @property
    def done(self) -> jax.Array:
        return jnp.logical_or(self.terminated, self.truncated)


NUM_ACTIONS = actions.NUM_ACTIONS
