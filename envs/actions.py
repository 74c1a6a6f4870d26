"""The discrete action space of VoxelCraft.

Layout (``A = NUM_ACTIONS``)::

    [0, 10)                       motor actions (MOTOR_ACTIONS)
    [PLACE_START, +len(PLACEABLE))  place_<item> on the targeted face
    [EQUIP_START, +len(EQUIPPABLE)) equip_<item> (armour, shield)
    [CRAFT_START, +NUM_RECIPES)     one action per craft/smelt recipe (content.RECIPES order)
"""
from __future__ import annotations

from envs import content

MOTOR_ACTIONS = ("noop", "forward", "back", "turn_left", "turn_right",
                 "look_up", "look_down", "jump", "attack", "use")
NOOP, FORWARD, BACK, TURN_LEFT, TURN_RIGHT, LOOK_UP, LOOK_DOWN, JUMP, ATTACK, USE = range(10)

PLACE_START = len(MOTOR_ACTIONS)
EQUIP_START = PLACE_START + len(content.PLACEABLE)
CRAFT_START = EQUIP_START + len(content.EQUIPPABLE)
NUM_ACTIONS = CRAFT_START + content.NUM_RECIPES

ACTION_NAMES: tuple[str, ...] = (
    MOTOR_ACTIONS
    + tuple(f"place_{p}" for p in content.PLACEABLE)
    + tuple(f"equip_{e}" for e in content.EQUIPPABLE)
    + tuple(r.name for r in content.RECIPES)
)
assert len(ACTION_NAMES) == NUM_ACTIONS
ACTION = {n: i for i, n in enumerate(ACTION_NAMES)}


def action_id(name: str) -> int:
    """Action index for ``name`` (e.g. ``"craft_stick"``, ``"place_furnace"``)."""
    if name not in ACTION:
        raise content.unknown_name_error("action", name, ACTION_NAMES)
    return ACTION[name]


def craft_action(recipe_name: str) -> int:
    return CRAFT_START + content.RECIPE[recipe_name]
