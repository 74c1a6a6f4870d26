"""Adaptation checkpoints: one orbax checkpoint per round (``round_NNN/``) with the BC store beside
it (``round_NNN.bc_store.npz``, written first, so a round whose manifest exists is whole).  This
module is the only one that knows the round-directory layout."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import jax
import numpy as np

from moec_jax.adapt.pipeline import Pipeline
from moec_jax.adapt.rounds import AdaptState
from moec_jax.infra import checkpoint as ckpt


def _bc_path(path: Path) -> Path:
    return path.parent / f"{path.name}.bc_store.npz"


def save_state(path: Path, st: AdaptState) -> None:
    """Orbax checkpoint of the memory (and monolithic params) with the JSON run state; the BC
    store goes to ``<path>.bc_store.npz`` first, so a checkpoint whose manifest exists is whole."""
    flat = {f"{s}_{i}": np.asarray(x) for s, d in st.bc_store.items() for i, x in enumerate(jax.tree.leaves(d))}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f"{path.name}.bc_store.tmp.npz"
    np.savez(tmp, **flat)
    tmp.replace(_bc_path(path))
    trees = {"memory": st.memory}
    if st.mono is not None:
        trees["mono"] = st.mono
    run_state = {"round": st.round, "env_steps": st.env_steps, "last_consolidation": st.last_consolidation,
                 "history": st.history, "count_curve": st.count_curve, "attribution": st.attribution,
                 "bc_slots": sorted(st.bc_store)}
    ckpt.save_checkpoint(path, trees, run_state=run_state)


def load_state(path: Path, template: AdaptState, sample_template: dict) -> AdaptState:
    """Restore what :func:`save_state` wrote (shapes checked against ``template``); a missing or
    unreadable BC store raises :class:`~moec_jax.infra.checkpoint.CheckpointError` naming it."""
    trees = {"memory": template.memory}
    if template.mono is not None:
        trees["mono"] = template.mono
    restored, manifest = ckpt.restore_checkpoint(path, trees)
    rs = manifest["run_state"]
    st = AdaptState(memory=restored["memory"], mono=restored.get("mono"), round=rs["round"],
                    env_steps=rs["env_steps"], last_consolidation=rs["last_consolidation"], history=rs["history"],
                    count_curve=rs["count_curve"], attribution=rs["attribution"])
    if rs["bc_slots"]:
        bc = _bc_path(path)
        try:
            data = np.load(bc)
        except (OSError, ValueError) as e:
            raise ckpt.CheckpointError(f"round checkpoint {str(path)!r}: its BC store {str(bc)!r} is missing or "
                                       f"unreadable ({type(e).__name__}: {e})") from e
        treedef = jax.tree.structure(sample_template)
        n = len(jax.tree.leaves(sample_template))
        for s in rs["bc_slots"]:
            try:
                st.bc_store[int(s)] = jax.tree.unflatten(treedef, [data[f"{s}_{i}"] for i in range(n)])
            except KeyError as e:
                raise ckpt.CheckpointError(f"round checkpoint {str(path)!r}: its BC store {str(bc)!r} lacks "
                                           f"slot {s} ({e})") from e
    return st


def sample_template(pipe: Pipeline) -> dict:
    """The structure of one BC sample (for restoring the store)."""
    obs = jax.device_get(pipe.policy.dummy_obs((pipe.cfg.bc_samples,)))
    return {"obs": obs, "cond": np.zeros((pipe.cfg.bc_samples, 3), np.int32),
            "action": np.zeros((pipe.cfg.bc_samples,), np.int32)}


def _rounds(adapt_dir: Path) -> list[Path]:
    return sorted(p for p in Path(adapt_dir).glob("round_*") if re.fullmatch(r"round_\d+", p.name))


def round_path(adapt_dir: str | Path, rnd: int) -> Path:
    """Where the checkpoint after ``rnd`` finished rounds lives."""
    return Path(adapt_dir) / f"round_{rnd:03d}"


def latest_round(adapt_dir: str | Path) -> Path | None:
    """The newest complete round checkpoint in ``adapt_dir`` (one whose manifest exists)."""
    done = [p for p in _rounds(Path(adapt_dir)) if (p / ckpt.MANIFEST).exists()]
    return done[-1] if done else None


def clean_partial_rounds(adapt_dir: str | Path) -> list[Path]:
    """Remove what a kill during a checkpoint write leaves behind (``round_NNN.tmp-*`` directories and
    ``*.bc_store.tmp.npz`` files); returns what was removed."""
    d = Path(adapt_dir)
    junk = sorted(list(d.glob("round_*.tmp-*")) + list(d.glob("round_*.bc_store.tmp.npz"))) if d.exists() else []
    for p in junk:
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    return junk


def save_round(adapt_dir: str | Path, st: AdaptState, keep: int = 2, pin: int | None = None) -> Path:
    """Checkpoint ``st`` as ``round_NNN`` (NNN = rounds done) and delete all but the newest ``keep``
    rounds (with their BC stores), except ``round_path(adapt_dir, pin)`` when ``pin`` is given."""
    path = round_path(adapt_dir, st.round)
    save_state(path, st)
    kept = None if pin is None else round_path(adapt_dir, pin)
    for old in _rounds(Path(adapt_dir))[:-keep]:
        if old != kept:
            shutil.rmtree(old, ignore_errors=True)
            _bc_path(old).unlink(missing_ok=True)
    return path


def load_round_memory(path: str | Path, template):
    """Only the expert memory of a round checkpoint (e.g. to watch an adapted controller)."""
    return ckpt.restore_checkpoint(path, {"memory": template})[0]["memory"]
