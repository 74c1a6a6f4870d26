"""Game content of VoxelCraft as data: items, blocks, tags, recipes, tools, fuels.

Everything here is compiled once, on the host, from the Minecraft 1.16.5 facts in
``envs/data/minecraft_1_16_5.json`` (a copy of ``shared/data``) plus the few
world-specific rows our world needs (birch/spruce wood, extra flowers, terrain
blocks).  The jitted dynamics only ever see the integer arrays in
:data:`TABLES`; adding a recipe is one row.

Deliberate departures from Minecraft (documented in the README too):

* one inventory count per item (no 36-slot stacks);
* the best tool in the inventory is wielded automatically (no hotbar action);
* recipes are shapeless rows (the 2x2 / 3x3 distinction is kept as "needs a
  crafting table within reach");
* smelting is instant and the furnace's fuel credit lives on the agent.
"""
from __future__ import annotations

import difflib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DATA_PATH = Path(__file__).parent / "data" / "minecraft_1_16_5.json"
DATA = json.loads(DATA_PATH.read_text())


def closest(name: str, valid, n: int = 5) -> list[str]:
    """Closest valid names to ``name`` (for error messages)."""
    return difflib.get_close_matches(name, list(valid), n=n, cutoff=0.4)


def unknown_name_error(kind: str, name: str, valid) -> KeyError:
    near = closest(name, valid)
    hint = f" Closest valid names: {', '.join(near)}." if near else ""
    return KeyError(f"Unknown {kind} {name!r}.{hint} ({len(list(valid))} valid {kind}s.)")


# --------------------------------------------------------------------------- items
# Pseudo-items of the data that are really tags or sources, not inventory items.
_NOT_ITEMS = {"flower"}
# World items the data file does not list (other wood types, flowers, terrain drops).
_WORLD_ITEMS = [
    "birch_log", "spruce_log", "birch_planks", "spruce_planks",
    "red_tulip", "white_tulip", "cornflower", "oxeye_daisy", "azure_bluet",
    "gravel", "sandstone", "snowball",
]

ITEM_NAMES: tuple[str, ...] = tuple(
    ["none"] + [n for n in DATA["items"] if n not in _NOT_ITEMS] + _WORLD_ITEMS
)
ITEM = {n: i for i, n in enumerate(ITEM_NAMES)}
NUM_ITEMS = len(ITEM_NAMES)


def item_id(name: str) -> int:
    if name not in ITEM:
        raise unknown_name_error("item", name, ITEM_NAMES[1:])
    return ITEM[name]


# --------------------------------------------------------------------------- tags
# A tag is a set of interchangeable items ("any #planks").  Every item is also a
# singleton tag with the same name, so recipe inputs and subgoal targets are
# always tag ids.  Members are consumed in the listed order.
_TAG_DEFS = {
    "planks": ["oak_planks", "birch_planks", "spruce_planks"],
    "logs": ["oak_log", "birch_log", "spruce_log"],
    "wooden_slabs": ["oak_slab"],
    "coals": ["coal", "charcoal"],
    "stone_crafting_materials": ["cobblestone"],
    "stone_tool_materials": ["cobblestone"],
    "small_flowers": [
        "dandelion", "poppy", "orange_tulip", "pink_tulip", "red_tulip", "white_tulip",
        "lily_of_the_valley", "cornflower", "oxeye_daisy", "azure_bluet",
    ],
}
# JARVIS plan names and subgoal names that mean a tag.
TAG_ALIASES = {
    "flower": "small_flowers", "logs_that_burn": "logs", "oak_logs": "oak_log",
    "wool": "white_wool", "yellow_flower": "dandelion", "white_flower": "lily_of_the_valley",
    "orange_flower": "orange_tulip", "pink_flower": "pink_tulip", "seeds": "wheat_seeds",
    "log": "logs",
}
TAG_NAMES: tuple[str, ...] = tuple(list(ITEM_NAMES) + list(_TAG_DEFS))
TAG = {n: i for i, n in enumerate(TAG_NAMES)}
NUM_TAGS = len(TAG_NAMES)
MAX_TAG_MEMBERS = max(len(v) for v in _TAG_DEFS.values())


def tag_id(name: str) -> int:
    """Tag (or item) id for ``name``, resolving aliases such as ``logs`` or ``flower``."""
    name = TAG_ALIASES.get(name, name)
    if name not in TAG:
        raise unknown_name_error("item or tag", name, list(TAG_NAMES[1:]) + list(TAG_ALIASES))
    return TAG[name]


def _tag_members_table() -> np.ndarray:
    """``[T, MAX_TAG_MEMBERS]`` int32 member item ids, padded with 0 (``none``)."""
    t = np.zeros((NUM_TAGS, MAX_TAG_MEMBERS), np.int32)
    for i, n in enumerate(ITEM_NAMES):
        t[i, 0] = i
    for n, members in _TAG_DEFS.items():
        t[TAG[n], : len(members)] = [ITEM[m] for m in members]
    return t


# --------------------------------------------------------------------------- blocks
@dataclass(frozen=True)
class Block:
    name: str
    solid: bool = True
    breakable: bool = True
    hits: int = 3  # attacks needed by hand (or with a tool of the wrong class)
    tool: str = "none"  # tool class that speeds it up and may be required: pickaxe|axe|shovel|shears
    min_tier: int = 0  # 0 hand, 1 wood/gold, 2 stone, 3 iron, 4 diamond (pickaxe tiers, App. data 3.11)
    drop: str = "none"  # item dropped when broken with a sufficient tool
    drop_count: int = 1
    drop_prob: float = 1.0
    drop_max: int = 0  # > drop_count: the count is uniform in [drop_count, drop_max] (redstone ore 4-5)
    alt_drop: str = "none"  # dropped instead of ``drop`` with probability ``alt_prob`` (gravel -> flint)
    alt_prob: float = 0.0
    colour: tuple[int, int, int] = (255, 0, 255)


_B = Block
BLOCKS: tuple[Block, ...] = (
    _B("air", solid=False, breakable=False, colour=(0, 0, 0)),
    _B("border", breakable=False, colour=(40, 40, 40)),  # world edge, unbreakable
    _B("bedrock", breakable=False, colour=(60, 60, 60)),
    _B("stone", hits=8, tool="pickaxe", min_tier=1, drop="cobblestone", colour=(125, 125, 125)),
    _B("dirt", hits=2, tool="shovel", drop="dirt", colour=(134, 96, 67)),
    _B("grass_block", hits=2, tool="shovel", drop="dirt", colour=(95, 159, 53)),
    _B("sand", hits=2, tool="shovel", drop="sand", colour=(219, 211, 160)),
    _B("sandstone", hits=4, tool="pickaxe", min_tier=1, drop="sandstone", colour=(216, 203, 155)),
    _B("gravel", hits=2, tool="shovel", drop="gravel", alt_drop="flint", alt_prob=0.1, colour=(136, 126, 126)),
    _B("water", solid=False, breakable=False, colour=(50, 90, 220)),
    _B("lava", solid=False, breakable=False, colour=(230, 100, 20)),
    _B("oak_log", hits=3, tool="axe", drop="oak_log", colour=(109, 85, 50)),
    _B("birch_log", hits=3, tool="axe", drop="birch_log", colour=(216, 215, 210)),
    _B("spruce_log", hits=3, tool="axe", drop="spruce_log", colour=(58, 37, 16)),
    _B("oak_leaves", hits=1, tool="shears", colour=(60, 140, 40)),
    _B("birch_leaves", hits=1, tool="shears", colour=(110, 160, 70)),
    _B("spruce_leaves", hits=1, tool="shears", colour=(40, 90, 50)),
    _B("grass", solid=False, hits=1, drop="wheat_seeds", drop_prob=0.125, colour=(110, 180, 60)),
    _B("fern", solid=False, hits=1, drop="wheat_seeds", drop_prob=0.125, colour=(80, 140, 60)),
    _B("dandelion", solid=False, hits=1, drop="dandelion", colour=(250, 230, 40)),
    _B("poppy", solid=False, hits=1, drop="poppy", colour=(220, 20, 20)),
    _B("orange_tulip", solid=False, hits=1, drop="orange_tulip", colour=(240, 140, 30)),
    _B("pink_tulip", solid=False, hits=1, drop="pink_tulip", colour=(240, 160, 200)),
    _B("red_tulip", solid=False, hits=1, drop="red_tulip", colour=(200, 30, 40)),
    _B("white_tulip", solid=False, hits=1, drop="white_tulip", colour=(235, 235, 235)),
    _B("lily_of_the_valley", solid=False, hits=1, drop="lily_of_the_valley", colour=(250, 250, 250)),
    _B("cornflower", solid=False, hits=1, drop="cornflower", colour=(70, 100, 230)),
    _B("oxeye_daisy", solid=False, hits=1, drop="oxeye_daisy", colour=(245, 245, 200)),
    _B("azure_bluet", solid=False, hits=1, drop="azure_bluet", colour=(200, 220, 250)),
    _B("peony", solid=False, hits=1, drop="peony", colour=(230, 150, 230)),
    _B("sunflower", solid=False, hits=1, drop="sunflower", colour=(255, 210, 0)),
    _B("snow", solid=False, hits=1, tool="shovel", min_tier=1, drop="snowball", colour=(250, 250, 255)),
    _B("coal_ore", hits=10, tool="pickaxe", min_tier=1, drop="coal", colour=(40, 40, 40)),
    _B("iron_ore", hits=10, tool="pickaxe", min_tier=2, drop="iron_ore", colour=(200, 160, 130)),
    _B("gold_ore", hits=10, tool="pickaxe", min_tier=3, drop="gold_ore", colour=(250, 220, 60)),
    _B("redstone_ore", hits=10, tool="pickaxe", min_tier=3, drop="redstone", drop_count=4, drop_max=5,
       colour=(180, 10, 10)),
    _B("diamond_ore", hits=10, tool="pickaxe", min_tier=3, drop="diamond", colour=(90, 230, 230)),
    _B("cobblestone", hits=8, tool="pickaxe", min_tier=1, drop="cobblestone", colour=(110, 110, 110)),
    _B("oak_planks", hits=3, tool="axe", drop="oak_planks", colour=(170, 135, 80)),
    _B("crafting_table", hits=3, tool="axe", drop="crafting_table", colour=(150, 100, 50)),
    _B("furnace", hits=10, tool="pickaxe", min_tier=1, drop="furnace", colour=(90, 90, 90)),
)
BLOCK_NAMES = tuple(b.name for b in BLOCKS)
BLOCK = {b.name: i for i, b in enumerate(BLOCKS)}
NUM_BLOCKS = len(BLOCKS)
assert NUM_BLOCKS < 256, "block ids are uint8"

# Items that can be placed as blocks (one place action each).
PLACEABLE = ("crafting_table", "furnace", "dirt", "cobblestone", "oak_planks", "sand")
PLACE_BLOCK = {"crafting_table": "crafting_table", "furnace": "furnace", "dirt": "dirt",
               "cobblestone": "cobblestone", "oak_planks": "oak_planks", "sand": "sand"}

FLOWER_BLOCKS = ("dandelion", "poppy", "orange_tulip", "pink_tulip", "red_tulip", "white_tulip",
                 "lily_of_the_valley", "cornflower", "oxeye_daisy", "azure_bluet", "peony", "sunflower")

# --------------------------------------------------------------------------- tools
# Tier of each pickaxe (data: tool_tiers.pickaxe_tier_order; golden harvests like wood)
# and mining speed multiplier (Minecraft: wood 2, stone 4, iron 6, diamond 8, gold 12).
TOOL_TIERS = {"wooden": (1, 2), "golden": (1, 12), "stone": (2, 4), "iron": (3, 6), "diamond": (4, 8)}
TOOL_CLASSES = ("pickaxe", "axe", "shovel")
# Melee damage of weapons (Minecraft 1.16 values, without attack cooldown).
WEAPON_DAMAGE = {
    "wooden_sword": 4, "golden_sword": 4, "stone_sword": 5, "iron_sword": 6, "diamond_sword": 7,
    "wooden_axe": 3, "golden_axe": 3, "stone_axe": 4, "iron_axe": 5, "diamond_axe": 6,
}
# Armour points (Minecraft 1.16) per equippable item and its slot.
EQUIP_SLOTS = ("head", "feet", "offhand")
EQUIPPABLE = {
    "iron_helmet": ("head", 2), "golden_helmet": ("head", 2), "diamond_helmet": ("head", 3),
    "golden_boots": ("feet", 1), "diamond_boots": ("feet", 3), "shield": ("offhand", 0),
}
for _n, (_slot, _) in EQUIPPABLE.items():
    assert DATA["items"][_n]["equip_slot"] == _slot, _n

# Food: health restored when eaten (Minecraft hunger points, used as healing here).
FOOD = {"cooked_beef": 8, "cooked_porkchop": 8, "cooked_mutton": 6, "cooked_chicken": 6,
        "beef": 3, "porkchop": 3, "mutton": 2, "chicken": 2}

# Fuel: items smelted per unit (data: fuel_items_smelted_per_unit), in the order a
# player (and JARVIS's smelt agent) burns them: coal/charcoal, then planks, then logs.
FUEL_ORDER = ("coal", "charcoal", "oak_planks", "birch_planks", "spruce_planks",
              "oak_log", "birch_log", "spruce_log", "oak_slab", "stick")


def _fuel_value(name: str) -> float:
    f = DATA["fuel_items_smelted_per_unit"]
    if name in f:
        return float(f[name])
    base = name.replace("birch_", "oak_").replace("spruce_", "oak_")
    return float(f[base])


# --------------------------------------------------------------------------- recipes
MAX_INPUTS = 4


@dataclass(frozen=True)
class Recipe:
    name: str  # action name, e.g. "craft_stick" or "smelt_iron_ingot"
    kind: str  # craft | smelt
    output: str
    count: int
    inputs: tuple[tuple[str, int], ...]  # (tag or item, count)
    station: str  # none | crafting_table | furnace
    source: str  # "data" (primary row of the data file) or why we added it


def _input_tag(item: str, tags: dict) -> str:
    if item not in tags:
        return item
    tag = tags[item].split(" ")[0]
    return {"oak_logs": "oak_log", "logs_that_burn": "logs"}.get(tag, tag)


def _build_recipes() -> tuple[Recipe, ...]:
    rows = []
    for name, it in DATA["items"].items():
        if it["kind"] not in ("craft", "smelt"):
            continue
        tags = it.get("input_tags") or {}
        inputs = tuple((_input_tag(k, tags), int(v)) for k, v in it["inputs"].items())
        rows.append(Recipe(f"{it['kind']}_{name}", it["kind"], name, int(it["output"]), inputs,
                           it["station"], "data"))
    # World-specific wood types: each log gives its own planks (as in Minecraft).
    for wood in ("birch", "spruce"):
        rows.append(Recipe(f"craft_{wood}_planks", "craft", f"{wood}_planks", 4, ((f"{wood}_log", 1),),
                           "none", "world: other wood types"))
    # Alternatives from the data whose ingredients exist in this world.
    alts = [
        ("white_wool", "string"), ("iron_ingot", "iron_nugget"), ("yellow_dye", "sunflower"),
        ("red_dye", "red_tulip"), ("orange_dye", "red_dye"), ("pink_dye", "peony"), ("pink_dye", "red_dye"),
    ]
    for out, key in alts:
        for alt in DATA["items"][out].get("alternatives", []):
            if alt["kind"] != "craft" or key not in alt["inputs"]:
                continue
            ins = tuple((k, int(v)) for k, v in alt["inputs"].items())
            suffix = "_".join(k for k, _ in ins)
            rows.append(Recipe(f"craft_{out}_from_{suffix}", "craft", out, int(alt["output"]), ins,
                               alt["station"], "data: alternative"))
    return tuple(rows)


RECIPES = _build_recipes()
NUM_PRIMARY_RECIPES = sum(r.source == "data" for r in RECIPES)
assert NUM_PRIMARY_RECIPES == 82, NUM_PRIMARY_RECIPES
RECIPE = {r.name: i for i, r in enumerate(RECIPES)}
NUM_RECIPES = len(RECIPES)

# --------------------------------------------------------------------------- mobs
@dataclass(frozen=True)
class Mob:
    name: str
    health: int
    hostile: bool
    drops: tuple[tuple[str, int, int], ...]  # (item, min, max) uniform, data output_range
    damage: int = 0
    colour: tuple[int, int, int] = (255, 255, 255)


def _drop(item: str) -> tuple[str, int, int]:
    r = DATA["items"][item].get("output_range") or [DATA["items"][item]["output"]] * 2
    return (item, int(r[0]), int(r[1]))


MOBS: tuple[Mob, ...] = (
    Mob("none", 0, False, ()),
    Mob("cow", 10, False, (_drop("beef"), _drop("leather")), colour=(80, 60, 40)),
    Mob("pig", 10, False, (_drop("porkchop"),), colour=(240, 160, 160)),
    Mob("sheep", 8, False, (_drop("mutton"), ("white_wool", 1, 1)), colour=(230, 230, 230)),
    Mob("chicken", 4, False, (_drop("chicken"), _drop("feather")), colour=(250, 250, 250)),
    Mob("zombie", 20, True, (), damage=3, colour=(40, 120, 60)),
    Mob("spider", 16, True, (_drop("string"),), damage=2, colour=(50, 40, 40)),
)
MOB_NAMES = tuple(m.name for m in MOBS)
MOB = {m.name: i for i, m in enumerate(MOBS)}
NUM_MOB_TYPES = len(MOBS)
MAX_DROPS = 2


def mob_id(name: str) -> int:
    if name not in MOB or name == "none":
        raise unknown_name_error("mob", name, MOB_NAMES[1:])
    return MOB[name]


# --------------------------------------------------------------------------- compiled tables
def _compile() -> dict[str, np.ndarray]:
    t: dict[str, np.ndarray] = {}
    t["tag_members"] = _tag_members_table()
    # Recipes: [R, MAX_INPUTS] input tag ids / counts, output item/count, station, kind.
    R = NUM_RECIPES
    t["rec_in_tag"] = np.zeros((R, MAX_INPUTS), np.int32)
    t["rec_in_cnt"] = np.zeros((R, MAX_INPUTS), np.int32)
    t["rec_out"] = np.zeros((R,), np.int32)
    t["rec_out_cnt"] = np.zeros((R,), np.int32)
    t["rec_table"] = np.zeros((R,), bool)
    t["rec_furnace"] = np.zeros((R,), bool)
    for r, rec in enumerate(RECIPES):
        assert len(rec.inputs) <= MAX_INPUTS
        for j, (tg, c) in enumerate(rec.inputs):
            t["rec_in_tag"][r, j] = tag_id(tg)
            t["rec_in_cnt"][r, j] = c
        t["rec_out"][r] = ITEM[rec.output]
        t["rec_out_cnt"][r] = rec.count
        t["rec_table"][r] = rec.station == "crafting_table"
        t["rec_furnace"][r] = rec.station == "furnace"
    # Blocks.
    nb = NUM_BLOCKS
    t["blk_solid"] = np.array([b.solid for b in BLOCKS], bool)
    t["blk_breakable"] = np.array([b.breakable for b in BLOCKS], bool)
    t["blk_hits"] = np.array([b.hits for b in BLOCKS], np.int32)
    t["blk_tool"] = np.array([(TOOL_CLASSES + ("shears",)).index(b.tool) + 1 if b.tool != "none" else 0
                              for b in BLOCKS], np.int32)
    t["blk_min_tier"] = np.array([b.min_tier for b in BLOCKS], np.int32)
    t["blk_drop"] = np.array([ITEM[b.drop] for b in BLOCKS], np.int32)
    t["blk_drop_cnt"] = np.array([b.drop_count for b in BLOCKS], np.int32)
    t["blk_drop_prob"] = np.array([b.drop_prob for b in BLOCKS], np.float32)
    t["blk_drop_max"] = np.array([max(b.drop_count, b.drop_max) for b in BLOCKS], np.int32)
    t["blk_alt_drop"] = np.array([ITEM[b.alt_drop] for b in BLOCKS], np.int32)
    t["blk_alt_prob"] = np.array([b.alt_prob for b in BLOCKS], np.float32)
    t["blk_colour"] = np.array([b.colour for b in BLOCKS], np.uint8)
    # Tools: per tool class (pickaxe, axe, shovel) the [I] tier and speed of each item.
    tier = np.zeros((3, NUM_ITEMS), np.int32)
    speed = np.ones((3, NUM_ITEMS), np.int32)
    for ci, cls in enumerate(TOOL_CLASSES):
        for mat, (tr, sp) in TOOL_TIERS.items():
            n = f"{mat}_{cls}"
            if n in ITEM:
                tier[ci, ITEM[n]] = tr
                speed[ci, ITEM[n]] = sp
    t["tool_tier"] = tier
    t["tool_speed"] = speed
    t["weapon_damage"] = np.ones((NUM_ITEMS,), np.int32)
    for n, d in WEAPON_DAMAGE.items():
        t["weapon_damage"][ITEM[n]] = d
    # Placeables / equippables / food / fuel.
    t["place_item"] = np.array([ITEM[p] for p in PLACEABLE], np.int32)
    t["place_block"] = np.array([BLOCK[PLACE_BLOCK[p]] for p in PLACEABLE], np.int32)
    t["equip_item"] = np.array([ITEM[n] for n in EQUIPPABLE], np.int32)
    t["equip_slot"] = np.array([EQUIP_SLOTS.index(s) for s, _ in EQUIPPABLE.values()], np.int32)
    t["armour_points"] = np.zeros((NUM_ITEMS,), np.int32)
    for n, (_, p) in EQUIPPABLE.items():
        t["armour_points"][ITEM[n]] = p
    t["food_item"] = np.array([ITEM[n] for n in FOOD], np.int32)
    t["food_heal"] = np.array(list(FOOD.values()), np.int32)
    t["fuel_item"] = np.array([ITEM[n] for n in FUEL_ORDER], np.int32)
    t["fuel_value"] = np.array([_fuel_value(n) for n in FUEL_ORDER], np.float32)
    # Mobs.
    t["mob_health"] = np.array([m.health for m in MOBS], np.int32)
    t["mob_hostile"] = np.array([m.hostile for m in MOBS], bool)
    t["mob_damage"] = np.array([m.damage for m in MOBS], np.int32)
    t["mob_colour"] = np.array([m.colour for m in MOBS], np.uint8)
    t["mob_drop_item"] = np.zeros((NUM_MOB_TYPES, MAX_DROPS), np.int32)
    t["mob_drop_min"] = np.zeros((NUM_MOB_TYPES, MAX_DROPS), np.int32)
    t["mob_drop_max"] = np.zeros((NUM_MOB_TYPES, MAX_DROPS), np.int32)
    for mi, m in enumerate(MOBS):
        for j, (it, lo, hi) in enumerate(m.drops):
            t["mob_drop_item"][mi, j] = ITEM[it]
            t["mob_drop_min"][mi, j] = lo
            t["mob_drop_max"][mi, j] = hi
    for v in t.values():
        v.setflags(write=False)
    return t


TABLES: dict[str, np.ndarray] = _compile()


def fuel_value(item: str) -> float:
    """Items smelted per unit of ``item`` as fuel (data ``fuel_items_smelted_per_unit``)."""
    if item not in FUEL_ORDER:
        raise unknown_name_error("fuel", item, FUEL_ORDER)
    return _fuel_value(item)


class DeviceTables:
    """``TABLES`` as device arrays, made on first use: importing ``envs`` does no device work (so
    ``jax.distributed`` can start first), and the arrays exist once per process however many
    modules read them.  Reads inside a trace are concrete (``jax.ensure_compile_time_eval``)."""

    def __init__(self, tables: dict):
        self._np, self._dev = tables, None

    def _load(self) -> dict:
        if self._dev is None:
            import jax
            import jax.numpy as jnp
            with jax.ensure_compile_time_eval():
                self._dev = {k: jnp.asarray(v) for k, v in self._np.items()}
        return self._dev

    def __getitem__(self, key):
        return self._load()[key]


DEVICE_TABLES = DeviceTables(TABLES)
