"""The committed base-controller card (``benchmarks/results/base_card.json``, written by
``python -m experiments.build.base_card``) covers every task and every motor subgoal the 77 plans use,
and the shipped checkpoint is the one it measured."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from envs import tasks as task_lib
from experiments.build import base_card
from moec_jax.nets.pretrained import DEFAULT_BACKBONE
from moec_jax.scripted import planner

ROOT = Path(__file__).resolve().parents[2]
CARD = ROOT / "benchmarks" / "results" / "base_card.json"


@pytest.fixture(scope="module")
def card():
    if not CARD.exists():
        pytest.fail(f"{CARD} is missing: run `python -m experiments.build.base_card`")
    return json.loads(CARD.read_text())


def plan_motor_subgoals() -> set[str]:
    out = set()
    for t in task_lib.tasks_in("all"):
        rows, n = planner.plan_array(planner.plan_task(t))
        for r in rows[:n]:
            if task_lib.VERBS[int(r[0])] in task_lib.MOTOR_VERBS:
                out.add(base_card.subgoal_name(r))
    return out


def test_card_has_every_task_group_and_plan_subgoal(card):
    names = {t.name for t in task_lib.tasks_in("all")}
    assert set(card["tasks"]) == names and len(names) == 77
    assert all(v["trials"] >= 10 for v in card["tasks"].values())
    assert set(card["groups"]) == set(task_lib.GROUPS)
    for g, v in card["groups"].items():
        assert 0.0 <= v["base"] <= 1.0 and 0.0 <= v["teacher"] <= 1.0
        rates = [t["base"] for t in card["tasks"].values() if t["group"] == g]
        assert v["tasks"] == len(rates) and v["base"] == pytest.approx(np.mean(rates))
    motor = plan_motor_subgoals()
    assert len(motor) == 21, sorted(motor)
    assert motor <= set(card["subgoal_summary"])
    assert all(card["subgoal_summary"][s]["teacher_attempts"] > 0 for s in motor)
    for row in card["subgoals"]:
        assert set(row["context"]) == {"biome", "light", "depth"} and row["subgoal"] in motor
        assert row["base"] is None or 0.0 <= row["base"] <= 1.0


def test_card_measured_the_shipped_checkpoint(card):
    shipped = json.loads((Path(DEFAULT_BACKBONE) / "card.json").read_text())
    assert "rounds" in shipped and shipped["transitions"] > 340_000  # DAgger, 10x the old 34k demo transitions
    from moec_jax.nets.pretrained import load_pretrained
    _, params = load_pretrained(DEFAULT_BACKBONE)
    assert card["meta"]["params_sha256"] == base_card.params_sha256(params)
