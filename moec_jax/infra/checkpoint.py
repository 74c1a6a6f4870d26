"""Checkpoints of parameter pytrees, optimiser state and run state (orbax-checkpoint).

Layout of a checkpoint directory ``PATH``::

    PATH/manifest.json      format, per tree the flattened leaf paths / shapes / dtypes, run state, config
    PATH/<tree name>/       one orbax ``StandardCheckpointer`` item per named tree (e.g. params, opt_state)

Each tree is stored as a flat dict ``{"00000": leaf, ...}`` in ``jax.tree_util`` flattening order, and
the manifest keeps every leaf's key path (``['head']['pi_out']['kernel']``), shape and dtype.  On
restore the expected template is compared with the manifest *before* reading any array, so a
mismatched structure, shape or dtype fails with a message naming the checkpoint path and the first
differences (orbax itself silently returns the saved shapes when the target's differ).  The restored
leaves are checked against the manifest again, then unflattened into the template's tree structure
(so optax NamedTuples and flax struct dataclasses come back as themselves).

Writes are atomic at two levels: orbax writes each item into a temporary directory and renames it on
commit, and :func:`save_checkpoint` builds the whole ``PATH`` in a sibling ``PATH.tmp-*`` directory
and renames it into place only after every item is committed (an existing ``PATH`` is replaced only
then).  A crash leaves either the old checkpoint or the new one, never a mix.
# WARN: host I/O, not jittable.
"""
from __future__ import annotations

import json
import os
import atexit
import shutil
import sys
import threading
import uuid
from pathlib import Path
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp

PyTree = Any
FORMAT = "moec-jax-checkpoint/1"
_QUIET = []
MANIFEST = "manifest.json"


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or does not match what the caller expects."""


def _leaf_spec(x) -> tuple[list[int], str]:
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        return [int(d) for d in x.shape], str(np.dtype(x.dtype))
    a = np.asarray(x)
    return [int(d) for d in a.shape], str(a.dtype)


def tree_spec(tree: PyTree) -> list[dict]:
    """``[{"path": keystr, "shape": [...], "dtype": str}, ...]`` in flattening order."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    out = []
    for path, leaf in flat:
        shape, dtype = _leaf_spec(leaf)
        out.append({"path": jax.tree_util.keystr(path), "shape": shape, "dtype": dtype})
    return out


def _key(i: int) -> str:
    return f"{i:05d}"


def describe_mismatch(saved: list[dict], expected: list[dict], limit: int = 8) -> list[str]:
    """Readable differences between two ``tree_spec`` lists (empty when they match)."""
    s = {d["path"]: d for d in saved}
    e = {d["path"]: d for d in expected}
    diffs = []
    missing = [p for p in e if p not in s]
    extra = [p for p in s if p not in e]
    if missing:
        diffs.append(f"{len(missing)} leaves expected but not saved, e.g. {missing[:limit]}")
    if extra:
        diffs.append(f"{len(extra)} leaves saved but not expected, e.g. {extra[:limit]}")
    for p in e:
        if p in s:
            if s[p]["shape"] != e[p]["shape"]:
                diffs.append(f"{p}: saved shape {tuple(s[p]['shape'])} != expected {tuple(e[p]['shape'])}")
            elif s[p]["dtype"] != e[p]["dtype"]:
                diffs.append(f"{p}: saved dtype {s[p]['dtype']} != expected {e[p]['dtype']}")
        if len(diffs) >= limit:
            diffs.append("...")
            break
    if not diffs and [d["path"] for d in saved] != [d["path"] for d in expected]:
        diffs.append("same leaves in a different flattening order")
    return diffs


def _jsonable(x):
    try:
        json.dumps(x)
        return x
    except TypeError:
        return json.loads(json.dumps(x, default=lambda o: o.item() if hasattr(o, "item") else str(o)))


def save_checkpoint(path: str | os.PathLike, trees: Mapping[str, PyTree], run_state: Mapping | None = None,
                    config: Mapping | None = None, overwrite: bool = True) -> Path:
    """Write ``trees`` (e.g. ``{"params": ..., "opt_state": ...}``), ``run_state`` (JSON: step counters ...)
    and ``config`` (JSON) to the directory ``path`` atomically.  Returns the path."""
    path = Path(path).absolute()
    if path.exists() and not overwrite:
        raise CheckpointError(f"checkpoint {str(path)!r} exists and overwrite=False")
    for name in trees:
        if not name.isidentifier():
            raise ValueError(f"tree name {name!r} must be an identifier")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f"{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        manifest = {"format": FORMAT, "trees": {}, "run_state": _jsonable(dict(run_state or {})),
                    "config": _jsonable(dict(config or {}))}
        ckptr = ocp.StandardCheckpointer()
        try:
            for name, tree in trees.items():
                manifest["trees"][name] = tree_spec(tree)
                leaves = jax.tree.leaves(tree)
                if leaves:
                    ckptr.save(tmp / name, {_key(i): np.asarray(x) for i, x in enumerate(leaves)})
            ckptr.wait_until_finished()
        finally:
            ckptr.close()
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True))
        old = None
        if path.exists():
            old = path.parent / f"{path.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(path, old)
        os.rename(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def load_manifest(path: str | os.PathLike) -> dict:
    """The checkpoint's manifest (trees' leaf specs, run_state, config); errors name the path."""
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist (or is not a directory)")
    mf = path / MANIFEST
    if not mf.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} has no {MANIFEST}: not a moec-jax checkpoint, "
                              f"or an incomplete write")
    try:
        manifest = json.loads(mf.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"checkpoint {str(path)!r}: {MANIFEST} is unreadable ({e})") from e
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT or "trees" not in manifest:
        raise CheckpointError(f"checkpoint {str(path)!r}: {MANIFEST} is not format {FORMAT!r}")
    return manifest


def _is_closed_loop_noise(unraisable) -> bool:
    exc = unraisable.exc_value
    return isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed"


class _ClosedLoopFilter:
    """While a restore runs, drop exactly the "Event loop is closed" RuntimeErrors that tensorstore's
    callbacks can raise in background threads once a read has failed (as unraisable exceptions or as
    thread exceptions); they can fire before the failure reaches our ``except``.  Anything else goes to
    the previous hooks, which are put back on exit."""

    def __enter__(self):
        self.unraisable, self.thread = sys.unraisablehook, threading.excepthook

        def unraisable(u):
            if not _is_closed_loop_noise(u):
                self.unraisable(u)

        def thread(args):
            if not _is_closed_loop_noise(args):
                self.thread(args)

        sys.unraisablehook, threading.excepthook = unraisable, thread
        return self

    def __exit__(self, *exc):
        sys.unraisablehook, threading.excepthook = self.unraisable, self.thread
        return False


def _quiet_finalisation() -> None:
    """After a failed orbax read, tensorstore still holds callbacks for orbax's closed event loop.  When they
    fire (in a background thread, or while the interpreter shuts down) each raises "RuntimeError: Event loop
    is closed" as an *unraisable* exception, whose traceback would be the last lines a user sees under our
    error.  So, on this failure path only: an unraisable hook drops exactly that exception (anything else
    goes to the previous hook), and at exit, once everything Python had to say is flushed, stderr is closed
    (during finalisation the hook may already be gone)."""
    if _QUIET:
        return
    _QUIET.append(True)
    previous = sys.unraisablehook

    def hook(unraisable):
        if not _is_closed_loop_noise(unraisable):
            previous(unraisable)

    sys.unraisablehook = hook

    def quiet():
        try:
            sys.stdout.flush()
            sys.stderr.flush()
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 2)
        except OSError:
            pass

    atexit.register(quiet)


def _read_tree(ckptr, path: Path, name: str, expected: list[dict]) -> list[np.ndarray]:
    """The leaves of tree ``name`` under ``path`` in manifest order, checked against ``expected``."""
    abstract = {_key(i): jax.ShapeDtypeStruct(tuple(d["shape"]), np.dtype(d["dtype"]))
                for i, d in enumerate(expected)}
    try:
        with _ClosedLoopFilter():
            got = ckptr.restore(path / name, abstract)
    except Exception as e:  # noqa: BLE001 - orbax raises many types for unreadable data
        _quiet_finalisation()
        raise CheckpointError(f"checkpoint {str(path)!r}, tree {name!r} could not be read "
                              f"(corrupt or incomplete): {type(e).__name__}: {e}") from e
    restored = []
    for i, d in enumerate(expected):
        x = got.get(_key(i)) if isinstance(got, dict) else None
        if x is None or list(np.shape(x)) != d["shape"] or str(np.dtype(x.dtype)) != d["dtype"]:
            found = None if x is None else (tuple(np.shape(x)), str(x.dtype))
            raise CheckpointError(f"checkpoint {str(path)!r}, tree {name!r}: stored leaf {d['path']} is "
                                  f"{found}, manifest says {(tuple(d['shape']), d['dtype'])} (corrupt)")
        restored.append(np.asarray(x))
    return restored


def restore_checkpoint(path: str | os.PathLike, templates: Mapping[str, PyTree]) -> tuple[dict, dict]:
    """Restore the named trees of ``templates`` (arrays or ``jax.ShapeDtypeStruct`` leaves) from ``path``.

    Trees in the checkpoint that are not asked for are not read.  Returns (trees with the templates'
    structures, manifest dict with ``run_state`` and ``config``).  Raises :class:`CheckpointError` naming
    the path and what differed (tree names, leaf paths, shapes, dtypes) or what is corrupt.
    """
    path = Path(path).absolute()
    manifest = load_manifest(path)
    out = {}
    ckptr = ocp.StandardCheckpointer()
    try:
        for name, template in templates.items():
            if name not in manifest["trees"]:
                raise CheckpointError(f"checkpoint {str(path)!r} has no tree {name!r} "
                                      f"(it has {sorted(manifest['trees'])})")
            saved, expected = manifest["trees"][name], tree_spec(template)
            diffs = describe_mismatch(saved, expected)
            if diffs:
                raise CheckpointError(f"checkpoint {str(path)!r}, tree {name!r} does not match the expected "
                                      f"structure: " + "; ".join(diffs))
            leaves, treedef = jax.tree_util.tree_flatten(template)
            if not leaves:
                out[name] = template
                continue
            restored = [jax.numpy.asarray(x) for x in _read_tree(ckptr, path, name, expected)]
            out[name] = jax.tree_util.tree_unflatten(treedef, restored)
    finally:
        ckptr.close()
    return out, manifest


def restore_leaves(path: str | os.PathLike, name: str) -> dict[str, np.ndarray]:
    """Tree ``name`` of a checkpoint as ``{leaf path: array}`` (the manifest's paths, e.g. ``'.z'`` or
    ``".heads['pi_out']['bias']"``), read without a template: for tools that inspect a finished run.
    Errors (a missing tree, corrupt data) are :class:`CheckpointError`s naming the path."""
    path = Path(path).absolute()
    manifest = load_manifest(path)
    if name not in manifest["trees"]:
        raise CheckpointError(f"checkpoint {str(path)!r} has no tree {name!r} (it has {sorted(manifest['trees'])})")
    specs = manifest["trees"][name]
    ckptr = ocp.StandardCheckpointer()
    try:
        leaves = _read_tree(ckptr, path, name, specs) if specs else []
    finally:
        ckptr.close()
    return {d["path"]: x for d, x in zip(specs, leaves)}
