"""Scaling over devices: env and PPO throughput at 1, 2, ... devices on the world axis (issue #9).

    python -m benchmarks.scaling [--devices 1 2] [--env-worlds 256] [--env-steps 100] \\
        [--ppo-worlds 64] [--ppo-updates 1] [--modes head_only full] [--out benchmarks/results/scaling.json]

For each device count ``D`` one subprocess runs ``benchmarks.env_throughput --devices D`` and one
runs ``benchmarks.ppo_throughput --devices D``, each started with
``XLA_FLAGS=--xla_force_host_platform_device_count=D`` on the CPU (the device count of a process is
fixed when JAX starts); on a GPU host pass ``--no-force-host-devices`` to use the real devices.
The device counts of one benchmark run back to back; ``loadavg_1_5_15min`` records the machine load
between runs (other jobs sharing the cores make the numbers noisy).  Every row gets ``speedup_vs_1`` = its SPS over the same benchmark's SPS at the smallest ``D``.
Writes one JSON (command, machine, rows, speedups) and prints it; ``--markdown`` also prints the
README table.

On a CPU, ``D`` host-platform devices are ``D`` XLA clients that share the machine's cores: they
split the same cores (each still uses XLA's intra-op threads), so on a 2-core machine the speedup is
about 1x or below; the numbers measure the sharding overhead, not a gain.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "scaling.json"
ROOT = Path(__file__).resolve().parent.parent


def _child_env(devices: int, force: bool) -> dict:
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f]
    if force:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
        env.setdefault("JAX_PLATFORMS", "cpu")
    env["XLA_FLAGS"] = " ".join(flags)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _run(cmd: list[str], env: dict, timeout: int) -> float:
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    if p.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed (rc {p.returncode}):\n{p.stdout[-2000:]}\n{p.stderr[-4000:]}")
    return time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--env-worlds", type=int, default=256)
    ap.add_argument("--env-steps", type=int, default=100)
    ap.add_argument("--ppo-worlds", type=int, default=64)
    ap.add_argument("--ppo-updates", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--modes", nargs="+", choices=["head_only", "full"], default=["head_only", "full"])
    ap.add_argument("--skip", nargs="*", choices=["env", "ppo"], default=[])
    ap.add_argument("--no-force-host-devices", action="store_true",
                    help="do not set --xla_force_host_platform_device_count (use the real accelerators)")
    ap.add_argument("--timeout", type=int, default=3600, help="seconds per subprocess")
    ap.add_argument("--out", default=None, help=f"write the JSON here (e.g. {RESULTS}); default: print only")
    ap.add_argument("--markdown", action="store_true", help="also print the README table")
    a = ap.parse_args(argv)
    if min(a.devices) < 1:
        ap.error(f"--devices {a.devices}: every device count must be >= 1")
    for name in ("env_worlds", "env_steps", "ppo_worlds", "ppo_updates", "repeats", "timeout"):
        if getattr(a, name) < 1:
            ap.error(f"--{name.replace('_', '-')}={getattr(a, name)} must be >= 1")
    for d in a.devices:
        for what, n in (("--env-worlds", a.env_worlds), ("--ppo-worlds", a.ppo_worlds)):
            if n % d:
                ap.error(f"{what} {n} must be a multiple of every device count (got --devices {a.devices})")
    if a.out:
        from moec_jax.infra import checks
        try:
            checks.writable_file(a.out, "--out")
        except ValueError as e:
            ap.error(str(e))
    force = not a.no_force_host_devices
    rows, load = [], {"start": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        # Per benchmark, the device counts back to back (the pair runs under similar machine load).
        for d in sorted(a.devices):
            env = _child_env(d, force)
            if "env" not in a.skip:
                out = Path(tmp) / f"env_{d}.jsonl"
                wall = _run([sys.executable, "-m", "benchmarks.env_throughput", "--num-envs", str(a.env_worlds),
                             "--steps", str(a.env_steps), "--devices", str(d), "--out", str(out)], env, a.timeout)
                for line in out.read_text().splitlines():
                    r = json.loads(line)
                    rows.append({"bench": "env", "mode": "random actions", "devices": d, "worlds": r["num_envs"],
                                 "sps": r["sps"], "compile_s": r["compile_s"],
                                 "reset_ms_per_world": r["reset_ms_per_world"], "process_wall_s": wall,
                                 "jax_devices": r["machine"]["devices"]})
            load[f"after_env_{d}"] = os.getloadavg()
        for d in sorted(a.devices):
            env = _child_env(d, force)
            if "ppo" not in a.skip:
                out = Path(tmp) / f"ppo_{d}.json"
                wall = _run([sys.executable, "-m", "benchmarks.ppo_throughput", "--num-envs", str(a.ppo_worlds),
                             "--updates", str(a.ppo_updates), "--repeats", str(a.repeats), "--devices", str(d),
                             "--modes", *a.modes, "--out", str(out)], env, a.timeout)
                res = json.loads(out.read_text())
                for r in res["rows"]:
                    rows.append({"bench": "ppo", "mode": r["mode"], "devices": d, "worlds": r["num_envs"],
                                 "rollout_len": r["rollout_len"], "sps": r["sps"],
                                 "seconds_per_update": r["seconds_per_update"], "compile_s": r["compile_s"],
                                 "finite": r["finite"], "process_wall_s": wall,
                                 "jax_devices": res["machine"]["devices"]})
            load[f"after_ppo_{d}"] = os.getloadavg()
    base = {}
    for r in rows:
        base.setdefault((r["bench"], r["mode"]), r["sps"])  # rows are in increasing device order
    for r in rows:
        r["speedup_vs_1"] = r["sps"] / base[(r["bench"], r["mode"])]
    from benchmarks.common import machine_info
    info = machine_info()
    info.pop("devices", None)  # the parent's; each row lists its own process's devices
    result = {"command": "python -m benchmarks.scaling " + " ".join(sys.argv[1:] if argv is None else argv),
              "date": time.strftime("%Y-%m-%d %H:%M:%S"), "forced_host_devices": force, "machine": info,
              "note": ("CPU host-platform devices share the same cores; speedup measures sharding overhead"
                       if force else "real devices"),
              "loadavg_1_5_15min": load, "rows": rows}
    text = json.dumps(result, indent=1, sort_keys=True)
    print(text)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text + "\n")
    if a.markdown:
        print(markdown(result))


def markdown(result: dict) -> str:
    lines = ["| benchmark | mode | worlds | devices | SPS | speedup vs 1 | compile s |", "|---|---|---:|---:|---:|---:|---:|"]
    for r in result["rows"]:
        worlds = f"{r['worlds']} x {r['rollout_len']}" if r["bench"] == "ppo" else str(r["worlds"])
        lines.append(f"| {r['bench']} | {r['mode']} | {worlds} | {r['devices']} | {r['sps']:.0f} | "
                     f"{r['speedup_vs_1']:.2f} | {r['compile_s']:.0f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
