"""The README's main command works from any folder: the shipped checkpoints are package data, found
from the installed package (not from the working directory), and the run stores absolute paths."""
from __future__ import annotations

import json
import os
import subprocess
import sys


def test_smoke_run_from_a_folder_outside_the_checkout(tmp_path):
    # The compile cache in the test's folder (through the variable the README names), not the user's home:
    # the run is hermetic and a warm cache from earlier runs cannot hide a compile.
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "xla")}
    p = subprocess.run([sys.executable, "-m", "experiments.run", "--preset", "smoke"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((tmp_path / "runs" / "smoke" / "results.json").read_text())
    cfg = res["meta"]["config"]
    assert cfg["backbone"].startswith("/") and cfg["encoder_ckpt"].startswith("/")
    assert res["meta"]["compile_cache"] == str(tmp_path / "xla") and any((tmp_path / "xla").iterdir())
    assert set(res["evaluations"]) >= {"base", "moec"} and "judge" in res["evaluations"]["moec"]
