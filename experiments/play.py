"""Play VoxelCraft by keyboard: a pygame window, or a headless terminal fallback.

    python -m experiments.play [--task NAME] [--biome B] [--seed S] [--headless] [--keys "w w e*3 c enter"]
                        [--screenshot PATH] [--view PIXELS]

The game is turn based: every key that maps to an action advances the world by one
step (mobs, time and gravity move only then; ``.`` waits a step).  Keys (both front-ends):

    w / s          forward / back            a / d, left / right   turn left / right
    up / down, r / f   look up / down        space                 jump (step up a ledge)
    e              attack: mine the block in view or hit a mob (hold it to keep mining)
    q              use: eat when hurt, shear a sheep
    c              craft / smelt menu        p  place menu          g  equip menu
      in a menu:   up / down (w / s) move, pgup / pgdn page, enter (space) do it, esc or the menu key close;
                   valid entries (the observation's action mask) come first and are highlighted
    .              wait one step             n  new world (next seed)       esc  quit (no menu open)

The window shows the first-person view (``envs.render.render`` at ``--view`` pixels),
a top-down map (``render.top_down``), health, time of day, biome, position, the block
in view, inventory and equipment, the task with its progress and the graph planner's
plan (``moec_jax.scripted.planner``) with each subgoal's count, and the last events.  The world
has no hunger: health regenerates slowly and food heals (``q``).

``--headless`` plays in the terminal: the same screen as text (an ASCII map around
the agent, with ANSI colour and a half-block first-person view when stdout is a
terminal); it reads lines of keys from stdin (``w w e*3`` presses w, w, then e three
times; an empty line waits a step).  ``--keys`` runs a scripted key sequence first;
with ``--screenshot PATH`` the window (pygame; works with ``SDL_VIDEODRIVER=dummy``)
is saved as a PNG after the script and the program exits.

Both front-ends drive one :class:`PlaySession` (state + ``press(key)``), whose jitted
reset / step / observe / view functions are compiled once per ``StaticEnvParams``.
"""
from __future__ import annotations

import argparse
import functools
import os
import sys
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from envs import actions as A
from envs import content, env as env_lib, observation, render as render_lib, tasks as task_lib
from envs.types import AGENT_FEATURES, BIOMES, EnvParams, EnvState, StaticEnvParams

MOTOR_KEYS = {
    "w": A.FORWARD, "s": A.BACK, "a": A.TURN_LEFT, "d": A.TURN_RIGHT, "left": A.TURN_LEFT, "right": A.TURN_RIGHT,
    "up": A.LOOK_UP, "down": A.LOOK_DOWN, "r": A.LOOK_UP, "f": A.LOOK_DOWN, "space": A.JUMP,
    "e": A.ATTACK, "q": A.USE, ".": A.NOOP,
}
MENU_KEYS = {"c": "craft", "p": "place", "g": "equip"}
MENU_TITLES = {"craft": "craft / smelt", "place": "place", "equip": "equip"}
KEY_NAMES = ("up", "down", "left", "right", "enter", "esc", "space", "pgup", "pgdn", "quit")
VALID_KEYS = frozenset(MOTOR_KEYS) | frozenset(MENU_KEYS) | frozenset(KEY_NAMES) | {"n"}
MAX_KEYS = 100_000  # scripted presses in one --keys (each is a jitted step)
KEY_HELP = ("w/s move  a/d turn  up/down look  space jump  e mine/hit  q use/eat  . wait",
            "c craft/smelt  p place  g equip  (menu: up/down, enter, esc)  n new world  esc quit")
YAW_ARROWS = (">", "v", "<", "^")  # yaw 0 +x (east, right), 1 +z (south, down), 2 -x, 3 -z
MENU_PAGE = 10


def _menu_actions(kind: str) -> tuple[int, ...]:
    if kind == "craft":
        return tuple(range(A.CRAFT_START, A.NUM_ACTIONS))
    if kind == "place":
        return tuple(range(A.PLACE_START, A.EQUIP_START))
    return tuple(range(A.EQUIP_START, A.CRAFT_START))


def action_label(a: int) -> str:
    """Human label of an action: recipes show inputs, output and station."""
    if a >= A.CRAFT_START:
        r = content.RECIPES[a - A.CRAFT_START]
        ins = " + ".join(f"{c} {n}" for n, c in r.inputs)
        station = {"none": "", "crafting_table": "  [table]", "furnace": "  [furnace]"}[r.station]
        verb = "smelt" if r.kind == "smelt" else "craft"
        return f"{verb} {r.count} {r.output} <- {ins}{station}"
    return A.ACTION_NAMES[a].replace("_", " ", 1)


# --------------------------------------------------------------------------- compiled functions
@functools.lru_cache(maxsize=8)
def _compiled(sp: StaticEnvParams):
    """(reset, step, observe) jitted once per static params; each also returns a small summary."""

    def summary(state, rows):
        cell, valid = env_lib.attack_target(state)
        return {"measures": jax.vmap(task_lib.subgoal_measure, (None, 0))(state, rows),
                "target": cell, "target_ok": valid, "place_ok": env_lib.place_cell(state)[1]}

    def reset(key, params, rows):
        state, ts = env_lib.reset(key, params, sp)
        return state, ts, summary(state, rows)

    def step(key, state, action, params, rows):
        state, ts = env_lib.step(key, state, action, params, sp)
        return state, ts, summary(state, rows)

    def observe(state, params, rows):
        obs = observation.observe(state, params, sp, env_lib.place_cell(state)[1])
        return obs, summary(state, rows)

    return jax.jit(reset), jax.jit(step), jax.jit(observe)


@functools.lru_cache(maxsize=8)
def _compiled_view(sp: StaticEnvParams, rp: render_lib.RenderParams, map_scale: int):
    return jax.jit(lambda s, p: (render_lib.render(s, p, sp, rp), render_lib.top_down(s, sp, map_scale)))


# --------------------------------------------------------------------------- the session
@dataclass
class Event:
    step: int
    text: str


class PlaySession:
    """One world played by keys; shared by the window, the terminal and the tests.

    Attributes after every key: ``state`` (device ``EnvState``), ``obs`` (``Observation``),
    ``host`` (``state`` as NumPy), ``mask`` (``[NUM_ACTIONS]`` bool action mask), ``measures``
    (``[P]`` counts of the plan's subgoals), ``events`` (list of :class:`Event`), ``menu``
    (``None`` or ``"craft"`` / ``"place"`` / ``"equip"``), ``cursor``, ``dead``, ``solved``,
    ``quit`` and ``last_action`` (name or ``None``).

    ``press(key)`` returns the action id it stepped the world with, or ``None`` (menu
    navigation, an invalid menu entry, an unknown key).
    """

    def __init__(self, task: str = "wooden_pickaxe", biome: str | None = None, seed: int = 0,
                 sp: StaticEnvParams = StaticEnvParams(), params: EnvParams | None = None,
                 state: EnvState | None = None, view: int = 128, map_scale: int | None = None):
        from moec_jax.scripted import planner  # host-side planner, for the plan panel

        self.task = task_lib.get_task(task)
        if biome is not None and biome not in BIOMES:
            raise content.unknown_name_error("biome", biome, BIOMES)
        self.sp = sp
        self.params = params if params is not None else task_lib.task_params(self.task, biome=biome)
        self.plan = planner.plan_task(self.task)
        rows, _ = planner.plan_array(self.plan)
        self._rows = jnp.asarray(rows)
        self._reset, self._step, self._observe = _compiled(sp)
        self.rp = render_lib.RenderParams(width=view, height=view)
        self.map_scale = map_scale or max(1, min(8, 192 // sp.size))
        self.seed = seed
        self.events: list[Event] = []
        self.menu: str | None = None
        self.cursor = 0
        self.quit = False
        self.last_action: str | None = None
        self.steps_taken = 0
        self.plan_ptr = 0
        if state is None:
            self.new_world(seed)
        else:
            self.set_state(state)

    # ---------------------------------------------------------------- world
    def new_world(self, seed: int | None = None) -> None:
        """A fresh world from ``seed`` (default: the next seed)."""
        self.seed = self.seed + 1 if seed is None else int(seed)
        self._key = jax.random.PRNGKey(self.seed)
        self._key, k = jax.random.split(self._key)
        state, ts, summ = self._reset(k, self.params, self._rows)
        self.plan_ptr = 0
        self._set(state, ts.observation, summ)
        self.dead = self.solved = False
        self.events.append(Event(0, f"new world: seed {self.seed}, biome {BIOMES[int(self.host.biome)]}"))
        self._advance_plan()

    def set_state(self, state: EnvState) -> None:
        """Play on from a given (e.g. hand-built) state."""
        obs, summ = self._observe(state, self.params, self._rows)
        self._key = jax.random.PRNGKey(self.seed)
        self.plan_ptr = 0
        self._set(state, obs, summ)
        self.dead = bool(self.host.health <= 0)
        self.solved = bool(self.host.success)
        self._advance_plan()

    def _set(self, state, obs, summ) -> None:
        self.state, self.obs = state, obs
        self.host = jax.device_get(state)
        s = jax.device_get(summ)
        self.mask = np.asarray(jax.device_get(obs.action_mask))
        self.measures = np.asarray(s["measures"])
        self.target, self.target_ok, self.place_ok = np.asarray(s["target"]), bool(s["target_ok"]), bool(s["place_ok"])

    def act(self, action: int) -> int:
        """Step the world with ``action``; records events (inventory changes, damage, success)."""
        if self.dead:
            self.events.append(Event(int(self.host.step), "you died: press n for a new world"))
            return action
        before = self.host
        self._key, k = jax.random.split(self._key)
        state, ts, summ = self._step(k, self.state, jnp.int32(action), self.params, self._rows)
        self._set(state, ts.observation, summ)
        self.last_action = A.ACTION_NAMES[action]
        self.steps_taken += 1
        t = int(self.host.step)
        diff = self.host.inventory.astype(int) - before.inventory.astype(int)
        changes = [f"{'+' if d > 0 else ''}{d} {content.ITEM_NAMES[i]}" for i, d in enumerate(diff) if d]
        if changes:
            self.events.append(Event(t, f"{self.last_action}: " + ", ".join(changes)))
        elif action == A.ATTACK and int(self.host.mine_hits) > 0:
            b = self._block(self.host.mine_target)
            self.events.append(Event(t, f"mining {b}: hit {int(self.host.mine_hits)}/{self.hits_needed(b)}"))
        hurt = float(before.health) - float(self.host.health)
        if hurt > 0:
            self.events.append(Event(t, f"took {hurt:g} damage (health {float(self.host.health):g}/20)"))
        if bool(ts.reward > 0):
            self.solved = True
            self.events.append(Event(t, f"TASK SOLVED: {self.task.name} in {t} steps"))
        if float(self.host.health) <= 0:
            self.dead = True
            self.events.append(Event(t, "you died: press n for a new world"))
        elif bool(ts.truncated):
            self.events.append(Event(t, f"step limit {int(self.params.max_steps)} reached (play on)"))
        self._advance_plan()
        return action

    # ---------------------------------------------------------------- keys
    def press(self, key: str) -> int | None:
        """Handle one key (see the module docstring); returns the action id taken, if any."""
        key = {"return": "enter", "escape": "esc", "page up": "pgup", "page down": "pgdn", " ": "space",
               "keypad enter": "enter"}.get(key, key)
        if self.menu is not None:
            return self._menu_key(key)
        if key in MOTOR_KEYS:
            return self.act(MOTOR_KEYS[key])
        if key in MENU_KEYS:
            self.open_menu(MENU_KEYS[key])
        elif key == "n":
            self.new_world()
        elif key in ("esc", "quit"):
            self.quit = True
        return None

    def press_all(self, keys) -> list[int | None]:
        return [self.press(k) for k in keys]

    def open_menu(self, kind: str) -> None:
        if kind not in MENU_TITLES:
            raise ValueError(f"menu {kind!r}: choose one of {tuple(MENU_TITLES)}")
        self.menu, self.cursor = kind, 0

    def menu_items(self) -> list[tuple[int, str, bool]]:
        """``(action id, label, valid)`` of the open menu: valid first, then in action order."""
        if self.menu is None:
            return []
        acts = _menu_actions(self.menu)
        items = [(a, action_label(a), bool(self.mask[a])) for a in acts]
        return sorted(items, key=lambda it: not it[2])

    def _menu_key(self, key: str) -> int | None:
        items = self.menu_items()
        n = len(items)
        if key in ("up", "w"):
            self.cursor = (self.cursor - 1) % n
        elif key in ("down", "s"):
            self.cursor = (self.cursor + 1) % n
        elif key == "pgup":
            self.cursor = max(0, self.cursor - MENU_PAGE)
        elif key == "pgdn":
            self.cursor = min(n - 1, self.cursor + MENU_PAGE)
        elif key in ("esc", "quit") or MENU_KEYS.get(key) == self.menu:
            self.menu = None
        elif key in MENU_KEYS:
            self.open_menu(MENU_KEYS[key])
        elif key in ("enter", "space"):
            a, label, valid = items[self.cursor]
            if not valid:
                self.events.append(Event(int(self.host.step), f"cannot {label.split(' <-')[0]}: {self.why_not(a)}"))
                return None
            self.act(a)
            after = self.menu_items()  # keep the cursor on the same entry if it moved
            ids = [it[0] for it in after]
            self.cursor = ids.index(a) if a in ids else min(self.cursor, len(after) - 1)
            return a
        return None

    # ---------------------------------------------------------------- host-side facts
    def why_not(self, a: int) -> str:
        """Why action ``a`` is masked out, in words."""
        inv = self.host.inventory
        if a < A.EQUIP_START:
            item = content.PLACEABLE[a - A.PLACE_START]
            return f"no {item} held" if inv[content.ITEM[item]] <= 0 else "no free cell in view to place into"
        if a < A.CRAFT_START:
            return f"no {list(content.EQUIPPABLE)[a - A.EQUIP_START]} held"
        from moec_jax.scripted.planner import np_tag_counts

        r = content.RECIPES[a - A.CRAFT_START]
        counts = np_tag_counts(np.asarray(inv))
        miss = [f"{c - int(counts[content.tag_id(n)])} more {n}" for n, c in r.inputs
                if counts[content.tag_id(n)] < c]
        agent = np.asarray(self.obs.agent)
        if r.station == "crafting_table" and agent[AGENT_FEATURES.index("table_in_reach")] < 0.5:
            miss.append("a crafting table within reach")
        if r.station == "furnace" and agent[AGENT_FEATURES.index("furnace_in_reach")] < 0.5:
            miss.append("a furnace within reach")
        if r.kind == "smelt" and not miss:
            miss.append("fuel (coal, charcoal, planks or logs besides the input)")
        return "needs " + ", ".join(miss)

    def hits_needed(self, block: str) -> int:
        """Attacks to break ``block`` with the best held tool (as ``env._attack``)."""
        T, b = content.TABLES, content.BLOCK[block]
        cls = int(T["blk_tool"][b])
        held = np.asarray(self.host.inventory) > 0
        speed = int(np.max(np.where(held, T["tool_speed"][cls - 1], 1))) if 1 <= cls <= 3 else 1
        return max(1, -(-int(T["blk_hits"][b]) // speed))

    def _block(self, cell) -> str:
        x, y, z = (int(v) for v in cell)
        return content.BLOCK_NAMES[int(self.host.blocks[x, y, z])]

    def looking_at(self) -> str:
        return self._block(self.target) if self.target_ok else "nothing in reach"

    def time_of_day(self) -> str:
        t, n = int(self.host.time), int(self.params.day_length)
        dusk = int(float(self.params.day_fraction) * n)
        return f"day, {dusk - t} steps to night" if t < dusk else f"night, {n - t} steps to dawn"

    def inventory(self) -> list[tuple[str, int]]:
        return [(content.ITEM_NAMES[i], int(c)) for i, c in enumerate(self.host.inventory) if c > 0]

    def equipped(self) -> list[tuple[str, str]]:
        return [(s, content.ITEM_NAMES[int(i)]) for s, i in zip(content.EQUIP_SLOTS, self.host.equipped) if i > 0]

    def task_progress(self) -> tuple[int, int]:
        """(held, needed) of the task's target (equipped items count, as ``env.task_success``)."""
        from moec_jax.scripted.planner import np_tag_counts

        held = np.asarray(self.host.inventory).copy()
        for i in self.host.equipped:
            if i > 0:
                held[int(i)] += 1
        return int(np_tag_counts(held)[content.tag_id(self.task.target)]), int(self.task.count)

    def plan_status(self) -> list[tuple[str, int, int, bool]]:
        """``(subgoal text, measure, count, done)`` per plan step.  ``done``: the plan pointer
        has passed it (as the controller's: it moves past subgoals that hold and never goes
        back, so ``mine logs x3`` stays done after the logs became planks)."""
        return [(str(g), int(m), g.count, i < self.plan_ptr) for i, (g, m) in enumerate(zip(self.plan, self.measures))]

    def _advance_plan(self) -> None:
        while self.plan_ptr < len(self.plan) and self.measures[self.plan_ptr] >= self.plan[self.plan_ptr].count:
            self.events.append(Event(int(self.host.step), f"subgoal done: {self.plan[self.plan_ptr]}"))
            self.plan_ptr += 1

    def position(self) -> str:
        x, y, z = (int(v) for v in self.host.pos)
        sp = self.sp
        from envs.describe import PITCH_NAMES, YAW_NAMES

        return (f"x={x - sp.pad} z={z - sp.pad} height={y - sp.pad_y}, facing {YAW_NAMES[int(self.host.yaw)]}, "
                f"looking {PITCH_NAMES[int(self.host.pitch)]}")

    def status_lines(self) -> list[str]:
        h = self.host
        held, need = self.task_progress()
        hearts = int(round(float(h.health) / 2))
        lines = [
            f"task: {self.task.name} ({self.task.group}): {held}/{need} {self.task.target}"
            + ("  SOLVED" if self.solved else "") + ("  DEAD" if self.dead else ""),
            f"  {self.task.instruction}",
            f"health {float(h.health):g}/20 {'#' * hearts}{'.' * (10 - hearts)}   step {int(h.step)}/"
            f"{int(self.params.max_steps)}   {self.time_of_day()}",
            f"biome {BIOMES[int(h.biome)]}   {self.position()}",
            f"looking at: {self.looking_at()}" + (f" (mining, hit {int(h.mine_hits)})" if int(h.mine_hits) else ""),
            "inventory: " + (", ".join(f"{n} x{c}" for n, c in self.inventory()) or "empty"),
            "equipped: " + (", ".join(f"{s}: {n}" for s, n in self.equipped()) or "nothing")
            + f"   fuel credit {float(h.fuel_credit):g}",
        ]
        return lines

    # ---------------------------------------------------------------- pictures
    def view(self) -> tuple[np.ndarray, np.ndarray]:
        """(first-person ``[view, view, 3]``, top-down map) uint8, rendered by one jitted call."""
        fn = _compiled_view(self.sp, self.rp, self.map_scale)
        fp, td = fn(self.state, self.params)
        return np.asarray(fp), np.asarray(td)

    def ascii_map(self, radius: int = 7) -> list[str]:
        """Rows (z) of characters (x) around the agent: for each column the first non-air
        block from head height down (upper case: blocks your way at feet or head height),
        mobs as their initial, you as an arrow."""
        h, sp = self.host, self.sp
        px, py, pz = (int(v) for v in h.pos)
        out = []
        mobs = {(int(p[0]), int(p[2])): content.MOB_NAMES[int(k)][0].upper()
                for k, p in zip(h.mobs.kind, h.mobs.pos) if k > 0 and abs(int(p[1]) - py) <= 3}
        for z in range(pz - radius, pz + radius + 1):
            row = []
            for x in range(px - radius, px + radius + 1):
                if (x, z) == (px, pz):
                    row.append(YAW_ARROWS[int(h.yaw)])
                elif (x, z) in mobs:
                    row.append(mobs[(x, z)])
                elif not (0 <= x < sp.shape[0] and 0 <= z < sp.shape[2]):
                    row.append("#")
                else:
                    row.append(_column_char(h.blocks[x, :, z], py))
            out.append(" ".join(row))
        return out

    def text_screen(self, color: bool = False) -> str:
        """The whole screen as text (the terminal front-end)."""
        lines = [f"VoxelCraft play   seed {self.seed}   last action: {self.last_action or '-'}"]
        if color:
            lines += half_block_image(self.view()[0][::max(1, self.rp.height // 32), ::max(1, self.rp.width // 32)])
        lines += self.status_lines()
        amap = self.ascii_map()
        lines.append("map (rows = z, you = arrow; UPPER = in your way):")
        lines += ["  " + r for r in amap]
        legend = sorted({c for r in amap for c in r.replace(" ", "")} & set(_LEGEND))
        lines.append("  " + "  ".join(f"{c} {_LEGEND[c]}" for c in legend))
        lines.append("plan (graph planner):")
        for i, (text, m, c, done) in enumerate(self.plan_status()):
            here = ">" if i == self.plan_ptr else " "
            lines.append(f" {here}[{'x' if done else ' '}] {text}  ({min(m, c)}/{c})")
        if self.menu is not None:
            lines += self.menu_lines(rows=12)
        lines.append("events:")
        lines += [f"  {e.step:5d}  {e.text}" for e in self.events[-5:]]
        lines += ["keys: " + KEY_HELP[0], "      " + KEY_HELP[1]]
        return "\n".join(lines)

    def menu_lines(self, rows: int = 12) -> list[str]:
        items = self.menu_items()
        n_valid = sum(v for _, _, v in items)
        start = max(0, min(self.cursor - rows // 2, len(items) - rows))
        out = [f"-- {MENU_TITLES[self.menu]} menu: {n_valid} possible now of {len(items)} "
               f"(entry {self.cursor + 1}; up/down, enter, esc) --"]
        for i in range(start, min(len(items), start + rows)):
            a, label, valid = items[i]
            out.append(f"{'>' if i == self.cursor else ' '} {'*' if valid else ' '} {label}")
        return out


# --------------------------------------------------------------------------- text helpers
_CHARS = {
    "air": " ", "border": "#", "bedrock": "#", "stone": "s", "dirt": "d", "grass_block": "g", "sand": "a",
    "sandstone": "a", "gravel": "v", "water": "~", "lava": "!", "oak_log": "l", "birch_log": "l",
    "spruce_log": "l", "oak_leaves": "e", "birch_leaves": "e", "spruce_leaves": "e", "grass": ",", "fern": ",",
    "snow": "'", "coal_ore": "c", "iron_ore": "i", "gold_ore": "o", "redstone_ore": "r", "diamond_ore": "x",
    "cobblestone": "b", "oak_planks": "p", "crafting_table": "t", "furnace": "u",
}
for _f in content.FLOWER_BLOCKS:
    _CHARS.setdefault(_f, "f")
_LEGEND = {"s": "stone", "d": "dirt", "g": "grass", "a": "sand", "v": "gravel", "~": "water", "!": "lava",
           "l": "log", "e": "leaves", ",": "tall grass", "'": "snow", "c": "coal", "i": "iron", "o": "gold",
           "r": "redstone", "x": "diamond", "b": "cobblestone", "p": "planks", "t": "table", "u": "furnace",
           "f": "flower", "#": "edge"}
_LEGEND.update({k.upper(): v for k, v in list(_LEGEND.items()) if k.isalpha()})
_LEGEND.update({m[0].upper(): m for m in content.MOB_NAMES[1:]})  # C cow, P pig, S sheep, Z zombie ...
_SOLID = content.TABLES["blk_solid"]


def _column_char(col: np.ndarray, feet_y: int) -> str:
    for y in range(feet_y + 1, max(feet_y - 4, -1), -1):
        b = int(col[y])
        if b != content.BLOCK["air"]:
            c = _CHARS.get(content.BLOCK_NAMES[b], "?")
            return c.upper() if (y >= feet_y and _SOLID[b]) else c
    return " "


def half_block_image(img: np.ndarray) -> list[str]:
    """ANSI 24-bit colour rows (two pixel rows per text row) of an ``[H, W, 3]`` uint8 image."""
    rows = []
    for y in range(0, img.shape[0] - 1, 2):
        cells = []
        for x in range(img.shape[1]):
            (r1, g1, b1), (r2, g2, b2) = img[y, x], img[y + 1, x]
            cells.append(f"\x1b[38;2;{r1};{g1};{b1}m\x1b[48;2;{r2};{g2};{b2}m\u2580")
        rows.append("".join(cells) + "\x1b[0m")
    return rows


def parse_keys(text: str) -> list[str]:
    """``"w w e*3 c enter"`` -> keys.  Tokens are key names (``up``, ``enter``, ``esc``,
    ``space``, ``pgup`` ...) or runs of single-character keys (``wwe`` = w, w, e);
    ``KEY*N`` repeats.  An empty line is one wait (``.``)."""
    keys: list[str] = []
    tokens = text.split()
    if not tokens:
        return ["."]
    for tok in tokens:
        rep = 1
        if "*" in tok:
            tok, _, n = tok.rpartition("*")
            if not n.isdigit() or not tok:
                raise ValueError(f"bad repeat {tok}*{n!r}: use KEY*N")
            rep = int(n)
        ks = [tok] if tok in KEY_NAMES or len(tok) == 1 else list(tok)
        bad = [k for k in ks if k not in VALID_KEYS]
        if bad:
            raise ValueError(f"unknown key {bad[0]!r} in {tok!r}; keys: {' '.join(sorted(VALID_KEYS))}")
        if len(keys) + rep * len(ks) > MAX_KEYS:
            raise ValueError(f"--keys asks for more than {MAX_KEYS} key presses ({tok}*{rep})")
        keys += ks * rep
    return keys


# --------------------------------------------------------------------------- front-ends
def run_terminal(session: PlaySession, stream_in=sys.stdin, stream_out=sys.stdout, color: bool | None = None,
                 max_lines: int | None = None) -> PlaySession:
    """Terminal play: print the screen, read a line of keys, repeat (EOF or ``quit`` ends)."""
    color = stream_out.isatty() if color is None else color
    interactive = stream_in.isatty()
    clear = "\x1b[2J\x1b[H" if (color and interactive) else ""
    read = 0
    while not session.quit:
        stream_out.write(clear + session.text_screen(color=color) + "\n")
        if interactive:
            stream_out.write("keys> ")
        stream_out.flush()
        line = stream_in.readline()
        if not line:
            break
        read += 1
        try:
            keys = parse_keys(line)
        except ValueError as e:
            session.events.append(Event(int(session.host.step), str(e)))
            continue
        for k in keys:
            session.press(k)
            if session.quit:
                break
        if max_lines is not None and read >= max_lines:
            break
    return session


class WindowLayout:
    """Pixel layout of the pygame window for a session's view and map sizes."""

    def __init__(self, session: PlaySession, scale: int = 3):
        self.fp_scale = max(1, 384 // session.rp.width) if scale is None else scale
        self.fp = session.rp.width * self.fp_scale, session.rp.height * self.fp_scale
        n = session.sp.size * session.map_scale
        self.map = (n, n)
        self.panel_x = self.fp[0] + 16
        self.width = self.panel_x + max(self.map[0], 520)
        self.height = max(self.fp[1] + 150, self.map[1] + 16 + 400)


def draw_window(surface, session: PlaySession, fonts, layout: WindowLayout) -> None:
    """Draw the whole window for ``session`` onto a pygame ``surface``."""
    import pygame

    font, small = fonts
    surface.fill((18, 18, 24))
    fp, td = session.view()
    img = pygame.surfarray.make_surface(np.ascontiguousarray(fp.swapaxes(0, 1)))
    surface.blit(pygame.transform.scale(img, layout.fp), (8, 8))
    # crosshair
    cx, cy = 8 + layout.fp[0] // 2, 8 + layout.fp[1] // 2
    pygame.draw.line(surface, (255, 255, 255), (cx - 6, cy), (cx + 6, cy))
    pygame.draw.line(surface, (255, 255, 255), (cx, cy - 6), (cx, cy + 6))
    surface.blit(pygame.surfarray.make_surface(np.ascontiguousarray(td.swapaxes(0, 1))), (layout.panel_x, 8))

    def text(x, y, s, colour=(230, 230, 230), f=None, width=None):
        f = f or small
        for line in _wrap(s, f, width) if width else [s]:
            surface.blit(f.render(line, True, colour), (x, y))
            y += f.get_linesize()
        return y

    # health bar under the view
    y = 8 + layout.fp[1] + 8
    hp = float(session.host.health)
    pygame.draw.rect(surface, (60, 20, 20), (8, y, layout.fp[0], 10))
    pygame.draw.rect(surface, (220, 40, 40), (8, y, int(layout.fp[0] * hp / 20), 10))
    y = text(8, y + 14, f"health {hp:g}/20   step {int(session.host.step)}   {session.time_of_day()}", f=font)
    for e in session.events[-6:]:
        y = text(8, y, f"{e.step:5d}  {e.text}", (200, 200, 150))
    # right panel under the map: task, status, plan
    x, y, w = layout.panel_x, 16 + layout.map[1], layout.width - layout.panel_x - 8
    held, need = session.task_progress()
    colour = (120, 230, 120) if session.solved else (255, 220, 120)
    y = text(x, y, f"task: {session.task.name} ({session.task.group})  {held}/{need} {session.task.target}"
             + ("  SOLVED" if session.solved else "") + ("  DEAD" if session.dead else ""), colour, font, w)
    y = text(x, y, session.task.instruction, (200, 200, 200), None, w)
    for line in session.status_lines()[3:]:
        y = text(x, y, line, width=w)
    y += 4
    y = text(x, y, "plan (graph planner):", (180, 200, 255), font)
    for i, (s, m, c, done) in enumerate(session.plan_status()):
        col = (140, 220, 140) if done else (255, 230, 140) if i == session.plan_ptr else (200, 200, 200)
        y = text(x, y, f"{'>' if i == session.plan_ptr else ' '} {'[x]' if done else '[ ]'} {s} ({min(m, c)}/{c})", col)
    if session.menu is not None:  # over the lower part of the first-person view
        lines = session.menu_lines(rows=10)
        lh = small.get_linesize()
        w, h = layout.fp[0], (len(lines) + 1) * lh
        mx, my = 16, 8 + max(0, layout.fp[1] - h) + lh // 2
        box = pygame.Surface((w, h), pygame.SRCALPHA)
        box.fill((0, 0, 0, 200))
        surface.blit(box, (8, my - lh // 2))
        lines = [lines[0].split(" (entry")[0] + " --"] + lines[1:]
        for i, line in enumerate(lines):
            while small.size(line)[0] > w - 12 and len(line) > 4:
                line = line[:-2]
            valid = len(line) > 2 and line[2] == "*"
            sel = line.startswith(">")
            col = (255, 255, 255) if i == 0 else (120, 240, 120) if valid else (130, 130, 130)
            if sel:
                pygame.draw.rect(surface, (60, 60, 110), (mx - 4, my, w - 8, small.get_linesize()))
            my = text(mx, my, line, col)
    yk = layout.height - 2 * small.get_linesize() - 6
    for line in KEY_HELP:
        yk = text(8, yk, line, (160, 160, 180))


def _wrap(s: str, font, width: int) -> list[str]:
    out, line = [], ""
    for word in s.split(" "):
        cand = f"{line} {word}" if line else word
        if line and font.size(cand)[0] > width:
            out.append(line)
            line = "    " + word
        else:
            line = cand
    return out + [line]


def run_window(session: PlaySession, keys=(), screenshot: str | None = None, scale: int | None = None) -> PlaySession:
    """The pygame window.  ``keys`` are pressed first; with ``screenshot`` the window is saved
    as a PNG after them and the function returns (no event loop: works headless)."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import pygame

    pygame.display.init()
    pygame.font.init()
    try:
        layout = WindowLayout(session, scale=scale)
        screen = pygame.display.set_mode((layout.width, layout.height))
        pygame.display.set_caption(f"VoxelCraft: {session.task.name}")
        fonts = (pygame.font.Font(None, 24), pygame.font.Font(None, 19))
        pygame.key.set_repeat(250, 70)
        for k in keys:
            session.press(k)
        draw_window(screen, session, fonts, layout)
        pygame.display.flip()
        if screenshot is not None:
            pygame.image.save(screen, screenshot)
            return session
        clock = pygame.time.Clock()
        while not session.quit:
            for ev in pygame.event.get():
                if ev.type == pygame.QUIT:
                    session.quit = True
                elif ev.type == pygame.KEYDOWN:
                    name = pygame.key.name(ev.key)
                    session.press(name)
                    draw_window(screen, session, fonts, layout)
                    pygame.display.flip()
            clock.tick(60)
    finally:
        pygame.quit()
    return session


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="wooden_pickaxe", help="benchmark task or subgoal (envs.tasks.TASKS)")
    ap.add_argument("--biome", default=None, choices=BIOMES, help="override the task's biome preference")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--headless", action="store_true", help="play in the terminal (no window)")
    ap.add_argument("--keys", default="", help="key script pressed first, e.g. 'w w e*3 c enter'")
    ap.add_argument("--screenshot", default=None, help="save the window as PNG after --keys and exit")
    ap.add_argument("--view", type=int, default=128, help="first-person render size in pixels (square)")
    ap.add_argument("--scale", type=int, default=3, help="window pixels per rendered pixel")
    ap.add_argument("--no-color", action="store_true", help="terminal: plain text")
    a = ap.parse_args(argv)
    try:
        task_lib.get_task(a.task)
        keys = parse_keys(a.keys) if a.keys.strip() else []
        if not 16 <= a.view <= 512:
            raise ValueError(f"--view={a.view} must be in [16, 512]")
        if not 1 <= a.scale <= 8:
            raise ValueError(f"--scale={a.scale} must be in [1, 8]")
        if a.headless and a.screenshot:
            raise ValueError("--screenshot needs the window (drop --headless; set SDL_VIDEODRIVER=dummy "
                             "to stay headless)")
        if a.screenshot:
            from moec_jax.infra import checks
            checks.writable_file(a.screenshot, "--screenshot", suffix=".png")
    except (KeyError, ValueError) as e:
        ap.error(str(e).strip('"'))
    if not a.headless:
        try:
            import pygame  # noqa: F401 - the window's only dependency, an optional extra
        except ImportError:
            if a.screenshot:
                ap.error("--screenshot needs pygame, which is not installed: pip install 'moec-jax[play]'")
            print("[play] pygame is not installed (pip install 'moec-jax[play]' for the window); "
                  "playing in the terminal (--headless)", file=sys.stderr)
            a.headless = True
    session = PlaySession(a.task, biome=a.biome, seed=a.seed, view=a.view)
    if a.headless:
        if a.screenshot:
            ap.error("--screenshot needs the window (drop --headless; set SDL_VIDEODRIVER=dummy to stay headless)")
        session.press_all(keys)
        run_terminal(session, color=False if a.no_color else None)
        return 0
    try:
        run_window(session, keys, a.screenshot, a.scale)
    except Exception as e:  # noqa: BLE001 - no display: fall back to the terminal
        import pygame

        if not isinstance(e, pygame.error) or a.screenshot:
            raise
        print(f"[play] no window ({e}); playing in the terminal (--headless)", file=sys.stderr)
        run_terminal(session, color=False if a.no_color else None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
