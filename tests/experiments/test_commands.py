"""Every command answers ``--help`` where it now lives (grouped by purpose: the main job at
``experiments.*``, model building in ``experiments.build``, analyses in ``experiments.analysis``,
equivalence checks in ``benchmarks.equivalence``), and the retired paths are gone."""
from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

MAIN_JOB = ["run", "report", "seeds", "watch", "play", "launch", "studies"]
BUILD = ["train_base", "base_card", "teacher_eval", "make_demos", "pretrain_encoder", "calibrate_encoder"]
ANALYSIS = ["arms", "route_radius", "merge_keys", "expert_curves", "base_deaths", "expert_attribution", "context_keys",
            "step_limits", "paper_cost"]  # first_expert: a library
EQUIVALENCE = ["eval_batching", "eval_compaction", "eval_sharing", "own_compaction", "clip_fidelity"]
THROUGHPUT = ["env_throughput", "ppo_throughput", "controller_throughput", "render_throughput", "routing_cost",
              "scaling", "expert_ppo", "compile_log"]
COMMANDS = ([f"experiments.{m}" for m in MAIN_JOB] + [f"experiments.build.{m}" for m in BUILD]
            + [f"experiments.analysis.{m}" for m in ANALYSIS] + [f"benchmarks.equivalence.{m}" for m in EQUIVALENCE]
            + [f"benchmarks.{m}" for m in THROUGHPUT])
_MAIN = {"experiments.studies": "experiments.studies.cli"}


@pytest.mark.parametrize("module", COMMANDS)
def test_command_answers_help(module, capsys):
    main = getattr(importlib.import_module(_MAIN.get(module, module)), "main", None)
    if main is None:
        pytest.fail(f"{module} has no main()")
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    assert "usage" in capsys.readouterr().out.lower()


def test_moved_commands_run_as_modules():
    """The real entry point, ``python -m``, for one command of each group (a fresh interpreter)."""
    for module in ("experiments.build.teacher_eval", "experiments.analysis.arms", "benchmarks.equivalence.eval_sharing"):
        p = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=120)
        assert p.returncode == 0 and "usage" in p.stdout.lower(), (module, p.stderr[-500:])


@pytest.mark.parametrize("old", ["experiments.train_base", "experiments.arms", "experiments.video",
                                 "experiments.pretrain", "benchmarks.eval_batching"])
def test_old_paths_are_gone(old):
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(old)
