"""Scale-out with JAX's own SPMD: a device mesh over the *world* axis (issue #9).

Data parallelism over worlds, nothing else: every array with a leading world axis ``[N, ...]``
(env states, env params, observations, PPO's per-world returns, the controller carry) is split
into ``N / D`` contiguous rows per device of a one-axis mesh ``("worlds",)`` of ``D`` devices;
parameters, optimiser state, the expert memory and PRNG keys are replicated.  The programs are the
unchanged single-device ones (``ppo.PPO.update_chunk``, ``controller.run``, ``VecEnv.step``):
``jax.jit`` gets the input / output shardings and the compiler (GSPMD / Shardy) partitions the
vmapped world computations, inserts the all-reduce that averages gradients over the world batch
and the gathers that global operations need (PPO's minibatch shuffle over the flattened batch,
optimistic resets' ``nonzero``, the judge's host callback).  No ``pmap``, no second code path:
one device is the same code with a one-device mesh, so results equal the single-device run for
the same seed up to float reduction order (``jax_threefry_partitionable`` makes random bits
independent of the sharding; it is the default since JAX 0.5).

Multi-host: every process runs the same program (SPMD).  :func:`initialize_distributed` must
run before any other JAX call, and importing ``envs`` (hence ``moec_jax``) already starts the
backend, so entry points go through ``python -m experiments.launch`` (flags or ``MOEC_*``
environment variables; it loads this file on its own, starts the runtime, then runs the module);
then ``jax.devices()`` lists the devices of all processes and
:func:`make_mesh` spans them.  :func:`shard_worlds` / :func:`replicate` build global arrays from
the host value every process holds (each process computes the same inputs from the same seed),
taking only its own rows.  Host reads of *replicated* results (metrics, params) work on every
process; sharded results need ``jax.experimental.multihost_utils.process_allgather``.

Typical use::

    from moec_jax.infra import sharding
    mesh = sharding.make_mesh()                       # all devices, axis "worlds"
    runner, hist = ppo.train(ppo_obj, runner, mesh=mesh)            # PPO
    carry, params = sharding.shard_controller_inputs(carry, env_params, mesh)  # controller
    cp, memory = sharding.replicate((cp, memory), mesh)
    out, trace = jax.jit(lambda k, c, p, cp, m: controller.run(k, c, p, cp, m, spec, steps))(
        key, carry, params, cp, memory)
"""
from __future__ import annotations

import argparse
import os
from typing import Any, Mapping, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

PyTree = Any
WORLDS = "worlds"

#: environment variables read by :func:`initialize_distributed` (flags win over them)
ENV_COORDINATOR = "MOEC_COORDINATOR"
ENV_NUM_PROCESSES = "MOEC_NUM_PROCESSES"
ENV_PROCESS_ID = "MOEC_PROCESS_ID"
ENV_LOCAL_DEVICE_IDS = "MOEC_LOCAL_DEVICE_IDS"
ENV_DEVICES = "MOEC_DEVICES"


# --------------------------------------------------------------------------- distributed start
def initialize_distributed(coordinator_address: Optional[str] = None, num_processes: Optional[int] = None,
                           process_id: Optional[int] = None, local_device_ids: Optional[Sequence[int]] = None,
                           env: Optional[Mapping[str, str]] = None, timeout_s: int = 300, log=None) -> bool:
    """Start multi-process JAX (``jax.distributed.initialize``) from arguments or the environment.

    Each argument left ``None`` is read from ``MOEC_COORDINATOR`` (``host:port`` of process 0's
    coordinator service), ``MOEC_NUM_PROCESSES``, ``MOEC_PROCESS_ID`` (``0 .. num_processes - 1``)
    and ``MOEC_LOCAL_DEVICE_IDS`` (comma-separated, optional: the local devices this process
    uses).  With none of the three set, or ``num_processes == 1``, nothing is started and the
    function returns False (a single process); otherwise all three are required.  Must run
    before any other JAX computation in the process.  Returns True when it initialised JAX.
    ``timeout_s``: how long to wait for the coordinator and the other processes; ``log``: a callable
    told what is being waited for (e.g. ``print`` to stderr).
    """
    env = os.environ if env is None else env
    coord = coordinator_address if coordinator_address is not None else env.get(ENV_COORDINATOR) or None
    nproc = num_processes if num_processes is not None else _env_int(env, ENV_NUM_PROCESSES)
    pid = process_id if process_id is not None else _env_int(env, ENV_PROCESS_ID)
    if local_device_ids is None and env.get(ENV_LOCAL_DEVICE_IDS):
        try:
            local_device_ids = [int(v) for v in env[ENV_LOCAL_DEVICE_IDS].split(",")]
        except ValueError:
            raise ValueError(f"environment variable {ENV_LOCAL_DEVICE_IDS}={env[ENV_LOCAL_DEVICE_IDS]!r} must be "
                             "comma-separated integers") from None
    if coord is None and nproc is None and pid is None:
        return False
    if nproc == 1 and coord is None:
        return False
    missing = [name for name, v in (("coordinator_address / " + ENV_COORDINATOR, coord),
                                    ("num_processes / " + ENV_NUM_PROCESSES, nproc),
                                    ("process_id / " + ENV_PROCESS_ID, pid)) if v is None]
    if missing:
        raise ValueError(f"multi-process JAX needs all of coordinator, process count and process id; "
                         f"missing: {', '.join(missing)}")
    if nproc < 1 or not 0 <= pid < nproc:
        raise ValueError(f"process_id={pid} must be in [0, num_processes={nproc})")
    if ":" not in coord:
        raise ValueError(f"coordinator={coord!r} must be host:port")
    if log is not None:
        log(f"[launch] process {pid} of {nproc}: waiting up to {timeout_s} s for the coordinator at {coord} "
            "and the other processes")
    try:
        jax.distributed.initialize(coordinator_address=coord, num_processes=nproc, process_id=pid,
                                   local_device_ids=local_device_ids, initialization_timeout=timeout_s)
    except RuntimeError as e:
        if "before any JAX calls" not in str(e):
            raise
        raise RuntimeError(
            "initialize_distributed must run before the XLA backend starts (before any JAX computation; "
            "importing envs or moec_jax does none).  Launch through `python -m experiments.launch [flags] "
            "-m MODULE ...`, which starts JAX's distributed runtime before the module runs") from e
    return True


def _env_int(env: Mapping[str, str], name: str) -> Optional[int]:
    v = env.get(name)
    if v in (None, ""):
        return None
    try:
        return int(v)
    except ValueError:
        raise ValueError(f"environment variable {name}={v!r} must be an integer") from None


def add_cli_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--devices N`` (devices on the world axis; default ``MOEC_DEVICES`` or all devices).

    Multi-host flags belong to the launcher (``python -m experiments.launch``): the distributed
    runtime has to start before the entry point imports ``envs``."""
    parser.add_argument("--devices", type=int, default=None,
                        help=f"devices on the world axis (default: ${ENV_DEVICES} or all devices of all processes)")
    return parser


def mesh_from_args(args: argparse.Namespace) -> Mesh:
    """:func:`make_mesh` from ``--devices`` (:func:`add_cli_args`) or ``MOEC_DEVICES``."""
    n = getattr(args, "devices", None)
    return make_mesh(n if n is not None else _env_int(os.environ, ENV_DEVICES))


# --------------------------------------------------------------------------- mesh and shardings
def make_mesh(num_devices: Optional[int] = None, axis: str = WORLDS, devices: Optional[Sequence] = None) -> Mesh:
    """A one-axis mesh ``(axis,)`` over ``num_devices`` devices (default: all of ``jax.devices()``,
    i.e. every device of every process).  Axis type ``Auto``: jit's sharding propagation decides
    the intermediate shardings (``jax.make_mesh`` defaults to ``Explicit`` in recent JAX).

    With several processes the mesh must span all global devices (each process must own rows).
    """
    devs = list(jax.devices() if devices is None else devices)
    n = len(devs) if num_devices is None else int(num_devices)
    if not 1 <= n <= len(devs):
        raise ValueError(f"num_devices={num_devices} must be in [1, {len(devs)}] (devices available: "
                         f"{len(devs)} {devs[0].platform}; for more CPU devices set "
                         f"XLA_FLAGS=--xla_force_host_platform_device_count=N before importing jax)")
    if jax.process_count() > 1 and n != len(devs):
        raise ValueError(f"num_devices={n}: with {jax.process_count()} processes the mesh must span all "
                         f"{len(devs)} global devices")
    axis_type = getattr(jax.sharding, "AxisType", None)
    if axis_type is not None and hasattr(jax, "make_mesh"):
        return jax.make_mesh((n,), (axis,), axis_types=(axis_type.Auto,), devices=devs[:n])
    return Mesh(np.asarray(devs[:n]), (axis,))  # older JAX: Auto is the only kind


def num_world_shards(mesh: Mesh, axis: str = WORLDS) -> int:
    """Devices along the world axis ``D``."""
    return int(mesh.shape[axis])


def world_sharding(mesh: Mesh, axis: str = WORLDS) -> NamedSharding:
    """Leading axis split over ``axis`` (``PartitionSpec(axis)``): ``[N, ...]`` -> ``[N / D, ...]`` per device."""
    return NamedSharding(mesh, P(axis))


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array (``PartitionSpec()``)."""
    return NamedSharding(mesh, P())


def check_divisible(num_worlds: int, mesh: Mesh, axis: str = WORLDS, what: str = "worlds") -> None:
    """Raise ``ValueError`` unless the device count along ``axis`` divides ``num_worlds``."""
    d = num_world_shards(mesh, axis)
    if num_worlds % d:
        raise ValueError(f"{num_worlds} {what} cannot be split evenly over {d} devices (mesh axis {axis!r}): "
                         f"the number of {what} must be a multiple of the device count")


def _put(x, sharding: NamedSharding):
    """``device_put`` that also works with several processes (each keeps only its own shards)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return jax.device_put(x, sharding)  # already global: a reshard
    if jax.process_count() == 1:
        return jax.device_put(x, sharding)
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return jax.random.wrap_key_data(_put(jax.random.key_data(x), sharding), impl=jax.random.key_impl(x))
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])


def _leaves_with_paths(tree):
    return jax.tree_util.tree_flatten_with_path(tree)


def shard_worlds(tree: PyTree, mesh: Mesh, axis: str = WORLDS, num_worlds: Optional[int] = None) -> PyTree:
    """Place every leaf ``[N, ...]`` with its leading world axis split over ``axis`` of ``mesh``.

    All leaves must share the leading size ``N`` (``num_worlds`` if given, else the first leaf's);
    ``N`` must be a multiple of the device count ``D``.  Each device holds rows
    ``[i * N / D, (i + 1) * N / D)``.  ``None`` subtrees stay ``None``.
    """
    leaves, treedef = _leaves_with_paths(tree)
    if not leaves:
        return tree
    n = num_worlds
    for path, x in leaves:
        shape = np.shape(x)
        if not shape:
            raise ValueError(f"shard_worlds: leaf {jax.tree_util.keystr(path)} is a scalar; every leaf needs a "
                             f"leading world axis (replicate scalars with sharding.replicate)")
        if n is None:
            n = shape[0]
        elif shape[0] != n:
            raise ValueError(f"shard_worlds: leaf {jax.tree_util.keystr(path)} has leading axis {shape[0]}, "
                             f"expected {n} worlds")
    check_divisible(n, mesh, axis)
    ws = world_sharding(mesh, axis)
    return jax.tree_util.tree_unflatten(treedef, [_put(x, ws) for _, x in leaves])


def replicate(tree: PyTree, mesh: Mesh) -> PyTree:
    """Place every leaf whole on every device of ``mesh`` (params, optimiser state, memory, keys)."""
    rs = replicated(mesh)
    return jax.tree.map(lambda x: _put(x, rs), tree)


def constrain_worlds(tree: PyTree, mesh: Optional[Mesh], axis: str = WORLDS) -> PyTree:
    """Inside jit: ``with_sharding_constraint`` of every leaf to the world sharding (identity
    when ``mesh`` is None or the leading size is not a multiple of ``D``)."""
    if mesh is None:
        return tree
    d = num_world_shards(mesh, axis)
    ws = world_sharding(mesh, axis)
    return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, ws) if x.ndim and x.shape[0] % d == 0 else x,
                        tree)


def describe(x: jax.Array) -> dict:
    """Host summary of how an array is laid out: sharding spec and each addressable shard's shape."""
    return {"shape": tuple(x.shape), "sharding": str(x.sharding),
            "shards": [(str(s.device), tuple(s.data.shape)) for s in x.addressable_shards]}


# --------------------------------------------------------------------------- PPO
def runner_shardings(runner, mesh: Mesh, axis: str = WORLDS):
    """A ``ppo.RunnerState`` of shardings: ``env``, ``obs``, ``ep_return`` over worlds; ``params``,
    ``opt_state``, ``key``, ``update``, ``nonfinite_at`` and the kept ``sample`` (if any) replicated."""
    ws, rs = world_sharding(mesh, axis), replicated(mesh)
    over = lambda t, s: jax.tree.map(lambda _: s, t)
    return runner.replace(params=over(runner.params, rs), opt_state=over(runner.opt_state, rs),
                          env=over(runner.env, ws), obs=over(runner.obs, ws), ep_return=ws, key=rs, update=rs,
                          nonfinite_at=rs, sample=over(runner.sample, rs))


def shard_runner(runner, mesh: Mesh, axis: str = WORLDS):
    """Place a ``ppo.RunnerState`` as :func:`runner_shardings` says (worlds split, the rest replicated)."""
    per_world = shard_worlds((runner.env, runner.obs, runner.ep_return), mesh, axis)
    rep = replicate((runner.params, runner.opt_state, runner.key, runner.update, runner.nonfinite_at,
                     runner.sample), mesh)
    env, obs, ep_return = per_world
    params, opt_state, key, update, nonfinite_at, sample = rep
    return runner.replace(params=params, opt_state=opt_state, env=env, obs=obs, ep_return=ep_return, key=key,
                          update=update, nonfinite_at=nonfinite_at, sample=sample)


def jit_update_chunk(ppo, runner, mesh: Mesh, axis: str = WORLDS):
    """``jax.jit(ppo.update_chunk)`` with the runner's shardings in and out, metrics replicated.

    The world batch of the rollout is split over devices; each (globally shuffled) minibatch is
    constrained to the world axis too (``PPO.mesh``), so every device computes the loss on its
    rows and the compiler's all-reduce makes the gradient the mean over the whole minibatch; the
    replicated params stay identical on every device.
    """
    import dataclasses
    if axis != WORLDS:
        raise ValueError(f"jit_update_chunk: PPO constrains minibatches to the {WORLDS!r} axis, got {axis!r}")
    sh = runner_shardings(runner, mesh, axis)
    ppo = dataclasses.replace(ppo, mesh=mesh)
    return jax.jit(ppo.update_chunk, in_shardings=(sh,), out_shardings=(sh, replicated(mesh)))


# --------------------------------------------------------------------------- controller scan
def shard_controller_inputs(carry, params, mesh: Mesh, axis: str = WORLDS):
    """``(ControllerCarry [N], EnvParams [N])`` placed with their world axis split over ``mesh``.

    Pair with ``replicate((cparams, memory), mesh)`` for the ``ControllerParams`` and the
    ``ExpertMemory``; then call the jitted ``controller.run`` on them unchanged: jit takes the
    inputs' shardings and partitions the scan over worlds (the judge's ``io_callback`` gathers its
    operands to one device on failure steps only).
    """
    return shard_worlds((carry, params), mesh, axis)
