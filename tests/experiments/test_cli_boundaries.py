"""Every command line fails fast on bad input: exit code 2, one clear line naming the bad value and
what is allowed, no traceback, before any compile (seconds), and nothing written.

Each case runs the CLI's ``main`` in this process from an empty temporary folder, a few also in a fresh
subprocess (``python -m``; the package is installed, so the modules are found from anywhere), then
checks the folder is still empty."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from moec_jax.nets.pretrained import DEFAULT_BACKBONE

BACKBONE = DEFAULT_BACKBONE
NOWHERE = "/proc/moec_nowhere"  # /proc takes no new files, even for root
LIMIT_S = 20.0  # importing jax dominates (2-4 s here); any compile or real work would take far longer


def _cases(tmp: Path):
    a_file = tmp / "a_file"
    a_dir = tmp / "a_dir"
    return [
        # experiments.run
        ("experiments.run", ["--set", "trials=2", "--set", "trials=3"], "trials"),
        ("experiments.run", ["--set", "tasks="], "tasks is empty"),
        ("experiments.run", ["--set", f"encoder_ckpt={BACKBONE}"], "needs a context-encoder"),
        ("experiments.run", ["--set", "backbone=/nonexistent/ckpt"], "no checkpoint there"),
        ("experiments.run", ["--seed", "99999999999999999999"], "seed=99999999999999999999"),
        ("experiments.run", ["--trials", "100000000"], "GiB"),
        ("experiments.run", ["--set", "eval_copies=0"], "eval_copies=0 must be >= 1"),
        ("experiments.run", ["--set", f"out_root={a_file}"], "is a file"),
        ("experiments.run", ["--compile-cache", f"{a_file}/cache"], "--compile-cache"),
        ("experiments.run", ["--name", ".."], "name='..'"),
        ("experiments.run", ["--name", "."], "name='.'"),
        ("experiments.run", ["--set", "trails=3"], "did you mean trials"),
        ("experiments.run", ["--set", "adapt.encoder=mineclip"], "adapt.encoder='mineclip'"),
        ("experiments.run", ["--preset", "papr"], "papr"),
        ("experiments.run", ["--resume", str(a_dir)], "config.json"),
        ("experiments.run", ["--set", "planner=llm"], "needs an endpoint"),
        ("experiments.run", ["--set", "ablations=plan_errors", "plan_errors.drop_rate=0", "plan_errors.count_rate=0",
                             "plan_errors.swap_rate=0"], "non-zero plan_errors"),
        ("experiments.run", ["--set", "ablations=route_radius", "route_gammas=0.6,1.5"], "route_gammas: 1.5"),
        ("experiments.analysis.route_radius", [str(a_dir), "--out", str(a_file)], "is a file"),
        ("experiments.analysis.route_radius", [str(a_dir), "--out", str(tmp / "rr")], "not a finished run directory"),
        # pretraining, encoder, demos, solvability
        ("experiments.build.train_base", ["--set", "teacher_radius=-1"], "teacher_radius=-1"),
        ("experiments.build.train_base", ["--set", "betaa=0.5"], "betaa"),
        ("experiments.build.train_base", ["--out", str(a_file)], "is a file"),
        ("experiments.build.base_card", ["--trials", "0"], "--trials=0"),
        ("experiments.build.base_card", ["--tasks", "iron_pickaxee"], "iron_pickaxee"),
        ("experiments.build.base_card", ["--ckpt", str(a_dir)], "no checkpoint"),
        ("experiments.analysis.base_deaths", ["--trials", "0"], "--trials=0"),
        ("experiments.analysis.step_limits", [str(a_dir), "--cap", "0"], "--cap=0"),
        ("experiments.analysis.step_limits", [str(a_dir)], "evals/base.json"),
        ("experiments.analysis.paper_cost", [str(a_dir), "--trials", "0"], "--trials=0"),
        ("experiments.analysis.paper_cost", [str(a_dir)], "results.json does not exist"),
        ("experiments.analysis.paper_cost", [str(tmp / "broken_run")], "not a run's results"),
        ("experiments.analysis.paper_table", [str(a_dir)], "not a finished run's results.json"),
        ("experiments.build.pretrain_encoder", ["--steps", "1", "--out", str(tmp / "enc")], "--steps=1"),
        ("experiments.build.pretrain_encoder", ["--out", str(a_file)], "is a file"),
        ("experiments.build.calibrate_encoder", ["--ckpt", BACKBONE, "--out", str(tmp / "cal")], "not a context encoder"),
        ("experiments.build.make_demos", ["--out", str(a_dir / "x.txt")], "must end in .npz"),
        ("experiments.build.make_demos", ["--out", str(a_file / "d.npz")], "is a file"),
        ("experiments.build.teacher_eval", ["--out", str(a_file)], "is a file"),
        ("experiments.build.teacher_eval", ["--tasks", "iron_pikaxe"], "iron_pickaxe"),
        ("experiments.build.teacher_eval", ["--contexts", "night_tiaga"], "night_taiga"),
        ("experiments.build.base_card", ["--contexts", "mountain"], "mountains"),
        ("experiments.run", ["--set", "contexts=taiga,nite"], "Closest valid names: night"),
        ("experiments.run", ["--set", "contexts=taiga,night,mountains,forest"], "multiple of the 4 contexts"),
        # viewers
        ("experiments.watch", [BACKBONE, "--out", str(a_file / "w.gif")], "is a file"),
        ("experiments.watch", [BACKBONE, "--task", "nope"], "nope"),
        ("experiments.watch", ["--scripted", "--out", str(a_file / "v.gif")], "is a file"),
        ("experiments.play", ["--headless", "--screenshot", str(tmp / "p.png")], "--screenshot needs the window"),
        ("experiments.play", ["--headless", "--keys", "w*99999999"], "more than"),
        ("experiments.play", ["--headless", "--keys", "zz"], "unknown key 'z'"),
        ("experiments.studies", ["spread", "--set", "eval_trial=3"], "did you mean eval_trials"),
        # launch
        ("experiments.launch", ["-m", "no.such.module"], "no such module"),
        ("experiments.launch", ["--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "5",
                                "-m", "experiments.run"], "process_id=5"),
        ("experiments.launch", ["-m", "experiments.run"], "MOEC_NUM_PROCESSES='two'"),
        # benchmarks
        ("benchmarks.routing_cost", ["--capacities", "abc"], "--capacities 'abc'"),
        ("benchmarks.routing_cost", ["--capacities", "0"], "--capacities '0'"),
        ("benchmarks.routing_cost", ["--capacities", "-5"], "--capacities '-5'"),
        ("benchmarks.routing_cost", ["--max-decisions", "0"], "--max-decisions=0"),
        ("benchmarks.routing_cost", ["--repeats", "0"], "--repeats=0"),
        ("benchmarks.env_throughput", ["--task", "wooden_pikaxe"], "wooden_pickaxe"),
        ("benchmarks.env_throughput", ["--out", str(a_dir)], "is a directory"),
        ("benchmarks.ppo_throughput", ["--num-envs", "3", "--rollout-len", "3"], "not divisible"),
        ("benchmarks.scaling", ["--devices", "0"], "--devices [0]"),
        ("benchmarks.render_throughput", ["--ckpt", BACKBONE], "not a context encoder"),
        ("benchmarks.expert_ppo", ["--repeats", "0"], "--repeats 0"),
        ("benchmarks.equivalence.eval_batching", [str(a_dir)], "no config.json"),
        ("benchmarks.equivalence.eval_batching", [str(a_dir), "--copies", "1"], "--copies 1"),
        ("benchmarks.expert_ppo", ["--preset", "random"], "trains no experts"),
        ("benchmarks.equivalence.eval_sharing", [str(a_dir)], "is not a finished run directory"),
        ("benchmarks.equivalence.eval_sharing", [str(tmp / "broken_run")], "is not a finished run directory"),
        ("experiments.analysis.expert_attribution", [str(a_dir)], "has no results.json"),
        ("experiments.analysis.expert_attribution", [str(a_dir), str(a_dir)], "distinct names"),
        ("experiments.analysis.expert_attribution", [str(tmp / "broken_run")], "is not readable JSON"),
        ("benchmarks.expert_ppo", ["--real", "9"], "--real 9 must be in [1, 8]"),
        # Output paths where nothing can be written (a virtual file system: permission bits say yes for root),
        # refused by the one probe (moec_jax.infra.checks) before any work, in every command that writes.
        *[(module, args, "nothing can be written in '/proc'") for module, args in (
            ("experiments.build.teacher_eval", ["--tasks", "dirt", "--trials", "1", "--out", NOWHERE]),
            ("experiments.build.make_demos", ["--out", NOWHERE + "/d.npz"]),
            ("experiments.run", ["--set", f"out_root={NOWHERE}"]),
            ("experiments.seeds", [str(a_dir), str(a_dir), "--out", NOWHERE]),
            ("experiments.watch", [BACKBONE, "--out", NOWHERE + "/w.gif"]),
            ("experiments.watch", ["--scripted", "--out", NOWHERE + "/e.gif"]),
            ("experiments.analysis.expert_curves", ["--out", NOWHERE + "/c.json"]),
            ("experiments.analysis.merge_keys", [str(a_dir), "--out", NOWHERE]),
            ("experiments.analysis.expert_attribution", [str(a_dir), "--out", NOWHERE]),
            ("experiments.analysis.arms", ["--a", str(a_dir), "--b", str(a_dir), "--out", NOWHERE]),
            ("experiments.studies", ["spread", "--out", NOWHERE]),
            ("experiments.build.base_card", ["--out", NOWHERE]),
            ("benchmarks.expert_ppo", ["--out", NOWHERE + "/x.jsonl"]),
            ("benchmarks.equivalence.eval_batching", [str(a_dir), "--out", NOWHERE + "/x.jsonl"]),
            ("benchmarks.equivalence.own_compaction", ["--out", NOWHERE + "/x.jsonl"]),
            ("experiments.analysis.step_limits", [str(a_dir), "--out", NOWHERE + "/x.json"]),
            ("experiments.analysis.paper_cost", [str(a_dir), "--out", NOWHERE + "/x.json"]),
            ("experiments.analysis.paper_table", [str(a_dir), "--out", NOWHERE]),
        )],
    ]


def _run(tmp: Path, module: str, args: list[str]):
    env = {k: v for k, v in os.environ.items() if not k.startswith("MOEC_LLM_")}  # no endpoint configured
    if module == "experiments.launch" and args[-1] == "experiments.run" and "--coordinator" not in args:
        env["MOEC_NUM_PROCESSES"] = "two"
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", module, *args], cwd=tmp, env=env, capture_output=True, text=True,
                       timeout=120)
    return p, time.perf_counter() - t0


_MAIN = {"experiments.studies": "experiments.studies.cli"}  # modules whose ``main`` lives elsewhere
SUBPROCESS = {0, 15, 45}  # cases also run as ``python -m`` in a fresh process (the real entry point)


def _run_in_process(module: str, args: list[str], monkeypatch, capsys):
    """``module.main(args)`` in this process: (exit code, stderr, seconds).  Importing jax once for
    all cases instead of once per subprocess keeps the suite fast; the checks are the same."""
    import importlib

    monkeypatch.delenv("MOEC_NUM_PROCESSES", raising=False)
    for k in [k for k in os.environ if k.startswith("MOEC_LLM_")]:
        monkeypatch.delenv(k)
    if module == "experiments.launch" and args[-1] == "experiments.run" and "--coordinator" not in args:
        monkeypatch.setenv("MOEC_NUM_PROCESSES", "two")
    main = importlib.import_module(_MAIN.get(module, module)).main
    capsys.readouterr()
    t0 = time.perf_counter()
    try:
        code = main(list(args))
    except SystemExit as e:
        code = e.code
    except Exception as e:  # noqa: BLE001 - reported as the failure it is
        import traceback
        return 1, "Traceback\n" + "".join(traceback.format_exception(e)), time.perf_counter() - t0
    return code, capsys.readouterr().err, time.perf_counter() - t0


def test_every_cli_fails_fast_on_bad_input(tmp_path, monkeypatch, capsys):
    """All the cases in one test, in this process (a few also as subprocesses); one setup of the folder."""
    (tmp_path / "a_file").write_text("in the way\n")
    (tmp_path / "a_dir").mkdir()
    (tmp_path / "broken_run").mkdir()
    (tmp_path / "broken_run" / "results.json").write_text("{not json")
    monkeypatch.chdir(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    bad = []
    for i, (module, args, needle) in enumerate(_cases(tmp_path)):
        runs = [_run_in_process(module, args, monkeypatch, capsys)]
        if i in SUBPROCESS:
            p, secs = _run(tmp_path, module, args)
            runs.append((p.returncode, p.stderr, secs))
        for code, stderr, secs in runs:
            err = stderr.strip().splitlines()
            last = err[-1] if err else ""
            problems = []
            if code != 2:
                problems.append(f"exit {code}")
            if "Traceback" in stderr:
                problems.append("traceback")
            if needle not in last:
                problems.append(f"last line {last!r} lacks {needle!r}")
            if secs > LIMIT_S:
                problems.append(f"took {secs:.1f} s")
            if problems:
                bad.append(f"{module} {' '.join(args)}: {'; '.join(problems)}\n{stderr[-600:]}")
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert not bad, "\n\n".join(bad)
    assert after == before, f"something was written: {sorted(set(after) - set(before))}"


def test_resume_with_a_missing_bc_store_is_refused_before_work(tmp_path, capsys):
    from experiments import config as cfg_lib, run
    from moec_jax.infra import checkpoint as ckpt
    d = tmp_path / "r"
    cfg = cfg_lib.RunConfig(name="r", out_root=str(tmp_path))
    d.mkdir()
    (d / "config.json").write_text(json.dumps(cfg.to_dict()))
    ckpt.save_checkpoint(d / "adapt" / "round_001", {"x": {"a": __import__("numpy").zeros(2)}},
                         run_state={"round": 1, "bc_slots": [3]})
    with pytest.raises(SystemExit) as e:
        run.parse(["--resume", str(d)])
    assert e.value.code == 2 and "round_001.bc_store.npz" in capsys.readouterr().err


def test_expert_curves_and_seeds_refuse_bad_arguments_before_work(capsys, tmp_path):
    from experiments.analysis import expert_curves
    from experiments import seeds
    for argv, needle in ((["--points", "0"], "--points"), (["--out", str(tmp_path / "x.txt")], ".json"),
                         (["--preset", "random"], "moec agent"), (["--preset", "nope"], "preset"),
                         (["--set", "adapt.ppo_updates=0"], "ppo_updates")):
        with pytest.raises(SystemExit):
            expert_curves.parse(argv)
        assert needle in capsys.readouterr().err, argv
    for argv, needle in (([str(tmp_path), "--out", str(tmp_path / "o")], "at least two"),
                         ([str(tmp_path), str(tmp_path / "b"), "--out", str(tmp_path / "o")], "not a finished run"),
                         ([str(tmp_path), str(tmp_path / "b"), "--out", __file__], "is a file, not a directory")):
        with pytest.raises(SystemExit):
            seeds.main(argv)
        assert needle in capsys.readouterr().err, argv
