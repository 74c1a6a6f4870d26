"""Start JAX's distributed runtime, then run a module: the multi-host entry point (issue #9).

    python -m experiments.launch --coordinator HOST:PORT --num-processes P --process-id I \\
        -m benchmarks.ppo_throughput --devices 2 ...

Every process of the job runs the same command with its own ``--process-id`` (0 .. P - 1);
process 0's host serves the coordinator at ``HOST:PORT``.  The three flags fall back to the
environment variables ``MOEC_COORDINATOR``, ``MOEC_NUM_PROCESSES``, ``MOEC_PROCESS_ID`` (and
``MOEC_LOCAL_DEVICE_IDS``); with none of them set the module just runs in one process.

Why a launcher: ``jax.distributed.initialize`` must run before the XLA backend starts.  Importing
``envs`` or ``moec_jax`` does no device work (their tables become device arrays on first use;
``tests/test_layers.py`` checks it), so this file imports :mod:`moec_jax.infra.sharding` normally
and calls :func:`~moec_jax.infra.sharding.initialize_distributed` before the module runs.
"""
from __future__ import annotations

import argparse
import importlib.util
import runpy
import sys

from moec_jax.infra import sharding


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog="python -m experiments.launch", description=__doc__,
                                 usage="python -m experiments.launch [--coordinator H:P --num-processes P "
                                       "--process-id I] -m MODULE [module args ...]",
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--coordinator", default=None, help="host:port of process 0 (or MOEC_COORDINATOR)")
    ap.add_argument("--num-processes", type=int, default=None, help="process count (or MOEC_NUM_PROCESSES)")
    ap.add_argument("--process-id", type=int, default=None, help="this process, 0-based (or MOEC_PROCESS_ID)")
    ap.add_argument("--timeout", type=int, default=300, help="seconds to wait for the coordinator (default 300)")
    cut = argv.index("-m") if "-m" in argv else len(argv)  # the launcher's flags end where the module's begin
    a = ap.parse_args(argv[:cut])
    if cut == len(argv):
        ap.error("-m MODULE is required")
    if cut + 1 >= len(argv):
        ap.error("-m needs a module name")
    module, rest = argv[cut + 1], argv[cut + 2:]
    try:
        found = importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        ap.error(f"-m {module!r}: no such module (e.g. experiments.run or benchmarks.ppo_throughput)")
    if a.timeout < 1:
        ap.error(f"--timeout={a.timeout} must be >= 1")
    try:
        sharding.initialize_distributed(a.coordinator, a.num_processes, a.process_id, timeout_s=a.timeout,
                                        log=lambda s: print(s, file=sys.stderr, flush=True))
    except ValueError as e:
        ap.error(str(e))
    sys.argv = [module] + rest
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
