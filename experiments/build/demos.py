"""The demonstration dataset format (written by ``experiments.build.make_demos``, read by pretraining).

One compressed ``.npz`` per dataset, ``N`` transitions in episode order:

* ``obs.<field>`` for every :class:`envs.types.Observation` field, stacked to ``[N, ...]``
  (``obs.blocks`` uint8 ``[N, wx, wy, wz]``, ``obs.inventory`` int16 ``[N, I]``,
  ``obs.action_mask`` bool ``[N, A]``, floats as float16 or float32);
* ``action`` int32 ``[N]``: the teacher's action at that observation;
* ``subgoal`` int32 ``[N, 3]``: the subgoal row (verb, target tag, count) being executed;
* ``episode_start`` bool ``[N]``: the first transition of an episode;
* ``biome`` int32 ``[N]``: the world's biome id;
* ``meta``: a JSON string (static env params, subgoal/biome mix, seeds, teacher success).

Only steps where the teacher is executing a *motor* subgoal are kept (the macro
executor handles craft/smelt/place/equip deterministically, so those are not
something to clone).
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from envs.types import Observation

OBS_FIELDS = tuple(Observation.__dataclass_fields__)
_COMPACT = {"inventory": np.int16, "equipped": np.int16, "mob_kind": np.int8,
            "mob_rel": np.float16, "mob_health": np.float16}


@dataclass
class DemoSet:
    """A loaded dataset: ``obs`` is an Observation of ``[N, ...]`` numpy arrays."""

    obs: Observation
    action: np.ndarray
    subgoal: np.ndarray
    episode_start: np.ndarray
    biome: np.ndarray
    meta: dict

    def __len__(self) -> int:
        return int(self.action.shape[0])

    def as_jax(self) -> Observation:
        """Observations as jnp arrays with the environment's dtypes (int32 / float32)."""
        def conv(name):
            x = getattr(self.obs, name)
            if name in ("blocks", "action_mask"):
                return jnp.asarray(x)
            if np.issubdtype(x.dtype, np.floating):
                return jnp.asarray(x, jnp.float32)
            return jnp.asarray(x, jnp.int32)
        return Observation(**{n: conv(n) for n in OBS_FIELDS})


def save_demos(path: str | Path, obs: Observation, action, subgoal, episode_start, biome, meta: dict) -> None:
    """Write a dataset atomically (temporary file, then ``os.replace``)."""
    path = Path(path)
    n = int(np.shape(action)[0])
    arrays = {}
    for name in OBS_FIELDS:
        x = np.asarray(getattr(obs, name))
        if x.shape[0] != n:
            raise ValueError(f"obs.{name} has {x.shape[0]} rows, expected {n} (one per action)")
        arrays[f"obs.{name}"] = x.astype(_COMPACT.get(name, x.dtype))
    arrays["action"] = np.asarray(action, np.int32)
    arrays["subgoal"] = np.asarray(subgoal, np.int32).reshape(n, 3)
    arrays["episode_start"] = np.asarray(episode_start, bool)
    arrays["biome"] = np.asarray(biome, np.int32)
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp.npz")
    os.close(fd)
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def load_demos(path: str | Path) -> DemoSet:
    """Read a dataset written by :func:`save_demos`; a wrong or partial file fails naming what is missing."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"demo dataset {str(path)!r} does not exist (make one with "
                                f"`python -m experiments.build.make_demos --out {path}`)")
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - report any unreadable file the same way
        raise ValueError(f"demo dataset {str(path)!r} is not a readable .npz file: {e}") from e
    need = [f"obs.{n}" for n in OBS_FIELDS] + ["action", "subgoal", "episode_start", "biome", "meta"]
    missing = [k for k in need if k not in z.files]
    if missing:
        raise ValueError(f"demo dataset {str(path)!r} lacks keys {missing} (has {sorted(z.files)})")
    obs = Observation(**{n: z[f"obs.{n}"] for n in OBS_FIELDS})
    return DemoSet(obs=obs, action=z["action"], subgoal=z["subgoal"], episode_start=z["episode_start"],
                   biome=z["biome"], meta=json.loads(str(z["meta"])))
