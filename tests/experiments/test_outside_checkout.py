"""The README's main command works from any folder: the shipped checkpoints are package data, found
from the installed package (not from the working directory), and the run stores absolute paths."""
from __future__ import annotations

import json
import subprocess
import sys


def test_smoke_run_from_a_folder_outside_the_checkout(tmp_path):
    p = subprocess.run([sys.executable, "-m", "experiments.run", "--preset", "smoke"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((tmp_path / "runs" / "smoke" / "results.json").read_text())
    cfg = res["meta"]["config"]
    assert cfg["backbone"].startswith("/") and cfg["encoder_ckpt"].startswith("/")
    assert set(res["evaluations"]) >= {"base", "moec"} and "judge" in res["evaluations"]["moec"]
