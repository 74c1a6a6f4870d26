"""experiments.play: scripted keys drive PlaySession and the state changes as the keys say; the pygame
window draws headless (SDL_VIDEODRIVER=dummy) and the terminal front-end reads key lines."""
from __future__ import annotations

import io
import os

import jax
import numpy as np
import pytest

from envs import actions as A, content
from experiments import play
from tests.conftest import flat_state, set_block

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")


@pytest.fixture(scope="module")
def flat(jit_reset, params, sp):
    """A flat grass world, agent at the centre facing +x, with an oak log in front at feet height."""
    s = flat_state(jit_reset(jax.random.PRNGKey(0), params)[0], sp)
    return set_block(s, np.asarray(s.pos) + np.array([1, 0, 0]), "oak_log")


def test_keys_move_turn_look_mine_and_craft_from_the_menu(flat, params, sp):
    s = play.PlaySession("wooden_pickaxe", sp=sp, params=params, state=flat, view=32)
    p0 = np.asarray(s.host.pos)
    assert s.looking_at() == "oak_log" and s.inventory() == []
    assert s.press("a") == A.TURN_LEFT and int(s.host.yaw) == 3
    assert s.press("d") == A.TURN_RIGHT and int(s.host.yaw) == 0
    assert s.press("up") == A.LOOK_UP and int(s.host.pitch) == 0
    s.press_all(["down", "down"])
    assert int(s.host.pitch) == 2
    s.press("up")
    assert s.press("w") == A.FORWARD and (np.asarray(s.host.pos) == p0).all()  # the log blocks the way
    # Mining the log: three attacks without an axe, then it is in the inventory and gone from the world.
    s.press_all(play.parse_keys("e*2"))
    assert s.inventory() == [] and "hit 2/3" in s.events[-1].text
    s.press("e")
    assert s.inventory() == [("oak_log", 1)] and s.looking_at() == "nothing in reach"
    assert "+1 oak_log" in s.events[-1].text
    assert s.plan_status()[0] == ("mine logs x3", 1, 3, False) and s.plan_ptr == 0
    s.press("w")
    assert (np.asarray(s.host.pos) == p0 + np.array([1, 0, 0])).all()
    # The craft menu: valid recipes (action mask) first; enter crafts planks.
    assert s.press("c") is None and s.menu == "craft"
    items = s.menu_items()
    assert items[0] == (A.craft_action("craft_oak_planks"), "craft 4 oak_planks <- 1 oak_log", True)
    assert sum(v for _, _, v in items) == 1 and len(items) == content.NUM_RECIPES
    assert s.press("w") is None and s.cursor == len(items) - 1  # menu keys move the cursor, not the agent
    s.press("s")
    assert s.press("enter") == A.craft_action("craft_oak_planks")
    assert dict(s.inventory()) == {"oak_planks": 4}
    valid = [a for a, _, v in s.menu_items() if v]
    assert set(valid) == {A.craft_action("craft_stick"), A.craft_action("craft_crafting_table")}
    # An entry that is not valid does not step the world and says why.
    step = int(s.host.step)
    names = [a for a, _, _ in s.menu_items()]
    s.cursor = names.index(A.craft_action("craft_wooden_pickaxe"))
    assert s.press("enter") is None and int(s.host.step) == step
    assert "needs" in s.events[-1].text and "crafting table" in s.events[-1].text
    s.press("esc")
    assert s.menu is None and not s.quit
    s.press("esc")
    assert s.quit
    screen = s.text_screen()
    assert "wooden_pickaxe" in screen and "oak_planks x4" in screen and " >[ ] mine logs x3  (0/3)" in screen


def test_window_draws_headless_and_terminal_reads_key_lines(flat, params, sp, tmp_path):
    from PIL import Image

    s = play.PlaySession("wooden_pickaxe", sp=sp, params=params, state=flat, view=32)
    out = tmp_path / "play.png"
    play.run_window(s, keys=play.parse_keys("e*3 c"), screenshot=str(out), scale=4)
    layout = play.WindowLayout(s, scale=4)
    assert Image.open(out).size == (layout.width, layout.height)
    assert dict(s.inventory()) == {"oak_log": 1} and s.menu == "craft"
    stdout = io.StringIO()
    play.run_terminal(s, io.StringIO("enter\n\nesc d w\nquit\n"), stdout, color=False)
    assert s.quit and dict(s.inventory()) == {"oak_planks": 4}
    assert int(s.host.yaw) == 1 and stdout.getvalue().count("VoxelCraft play") == 4
    assert play.parse_keys("wa up e*2") == ["w", "a", "up", "e", "e"] and play.parse_keys("  ") == ["."]
    with pytest.raises(ValueError, match="KEY"):
        play.parse_keys("e*x")
