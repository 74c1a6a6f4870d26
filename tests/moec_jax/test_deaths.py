"""What hurt a world's agent and who acted when it died: ``moec_jax.adapt.deaths`` against a per-world
reference on random traces split into chunks, and by hand."""
from __future__ import annotations

import numpy as np
import pytest

from envs import content
from moec_jax.adapt import deaths
from moec_jax.control import controller as C


def random_trace(rng, T, n):
    """A controller-like trace: each world live for a prefix of the steps (some never, some to the end)."""
    length = rng.integers(0, T + 1, n)
    live = np.arange(T)[:, None] < length[None, :]
    code = rng.choice([C.MACRO, C.BASE, 0, 1, 2], size=(T, n), p=[0.3, 0.4, 0.1, 0.1, 0.1])
    row = np.zeros((T, n, 3), np.int32)
    row[..., 1] = rng.integers(0, 5, (T, n))
    hurt = np.where(rng.random((T, n, 3)) < 0.1, rng.integers(1, 5, (T, n, 3)), 0).astype(np.float32)
    return {"live": live, "expert": code, "row": row, "hurt": hurt}, length


def reference(trace, length, W):
    """Per world, by a Python loop over its live steps."""
    n = length.size
    out = {"damage": np.zeros((n, 3), np.float32), "final": np.zeros((n, 3), np.float32), "code": np.full(n, C.MACRO), "tag": np.zeros(n, np.int64),
           "last_expert": np.full(n, -1), "seen": np.zeros(n, np.int64)}
    for w in range(n):
        steps = [t for t in range(trace["live"].shape[0]) if trace["live"][t, w]][-W:]
        if not steps:
            continue
        out["damage"][w] = sum(trace["hurt"][t, w] for t in steps)
        out["final"][w] = trace["hurt"][steps[-1], w]
        out["code"][w] = trace["expert"][steps[-1], w]
        out["tag"][w] = trace["row"][steps[-1], w, 1]
        ex = [trace["expert"][t, w] for t in steps if trace["expert"][t, w] >= 0]
        out["last_expert"][w] = ex[-1] if ex else -1
        out["seen"][w] = len(steps)
    return out


@pytest.mark.parametrize("chunk,W", [(7, 5), (3, 5), (50, 30), (1, 1)])
def test_last_steps_match_a_per_world_reading(chunk, W):
    rng = np.random.default_rng(chunk * 100 + W)
    T, n = 50, 40
    trace, length = random_trace(rng, T, n)
    tail = deaths.LastSteps(n, window=W)
    for t0 in range(0, T, chunk):
        tail.feed({k: v[t0:t0 + chunk] for k, v in trace.items()})
    got, ref = tail.rows(), reference(trace, length, W)
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
    # Copies: the rows of one slice are that slice's.
    half = tail.rows(slice(10, 20))
    np.testing.assert_array_equal(half["damage"], ref["damage"][10:20])


def test_world_deaths_and_counts_by_hand():
    tag = content.TAG_NAMES.index("iron_ore")
    last = {"damage": np.array([[0, 8, 3], [2, 0, 9], [0, 0, 0], [5, 5, 0]], np.float32),
            "final": np.array([[0, 0, 3], [0, 0, 3], [0, 0, 0], [0, 4, 0]], np.float32),
            "code": np.array([2, C.BASE, C.MACRO, C.MACRO]), "tag": np.array([tag, tag, 0, tag]),
            "last_expert": np.array([2, 1, -1, -1]), "seen": np.array([30, 30, 4, 30])}
    rows = deaths.world_deaths(last, ["died", "died", "solved", "died"])
    assert rows[2] is None
    assert rows[0] == {"cause": "lava", "killed_by": "mob", "by": "expert", "slot": 2, "subgoal": "iron_ore", "expert_in_window": 2,
                       "damage": [0.0, 8.0, 3.0]}
    assert rows[1]["cause"] == "mob" and rows[1]["by"] == "base" and rows[1]["slot"] == -1
    assert rows[3]["cause"] == "fall" and rows[3]["killed_by"] == "lava"  # a tie goes to the earlier source
    assert deaths.cause([0, 0, 0]) is None  # no damage: no cause (a death always has some)
    assert deaths.world_deaths({k: v for k, v in last.items() if k != "final"}, ["died"] * 4)[0]["killed_by"] is None
    assert rows[3]["by"] == "macro"
    c = deaths.death_counts(rows)
    assert c == {"died": 3, "cause": {"fall": 1, "lava": 1, "mob": 1}, "by": {"expert": 1, "base": 1, "macro": 1},
                 "expert_in_window": 2, "expert_subgoal": {"iron_ore": {"fall": 0, "lava": 1, "mob": 0}}}
    assert deaths.death_counts(rows, keep=[True, False, True, False])["died"] == 1
    with pytest.raises(ValueError, match="3 world ends for 4 worlds"):
        deaths.world_deaths(last, ["died"] * 3)
    with pytest.raises(ValueError, match="window=0"):
        deaths.LastSteps(3, window=0)
