"""GIF export of an episode for the README, debugging and ``watch``/``play``.

``save_gif(frames, path, fps=8, scale=4, overlay=None)`` writes ``frames``
(``[T, H, W, 3]`` uint8 array or a list of such frames) as an animated GIF,
upscaled by an integer factor (nearest neighbour, so voxels stay sharp), with an
optional ``overlay(t, PIL.ImageDraw.ImageDraw, (W, H))`` callback to draw text per
frame (e.g. the action or subgoal).  ``side_by_side`` joins a first-person and a
top-down sequence.  Host-side only (Pillow); written atomically.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable, Sequence

import numpy as np


def _as_frames(frames) -> np.ndarray:
    arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ValueError(f"frames must be [T, H, W, 3], got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError("frames is empty")
    if arr.dtype != np.uint8:
        raise ValueError(f"frames must be uint8, got {arr.dtype}")
    return arr


def upscale(frames: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour integer upscaling of ``[..., H, W, 3]``."""
    if not (isinstance(scale, int) and 1 <= scale <= 32):
        raise ValueError(f"scale={scale!r} must be an int in [1, 32]")
    return np.repeat(np.repeat(frames, scale, axis=-3), scale, axis=-2)


def side_by_side(a, b, gap: int = 2) -> np.ndarray:
    """Join two ``[T, H, W, 3]`` sequences horizontally (shorter height padded black)."""
    a, b = _as_frames(a), _as_frames(b)
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"sequences differ in length: {a.shape[0]} vs {b.shape[0]}")
    h = max(a.shape[1], b.shape[1])
    pad = lambda x: np.pad(x, ((0, 0), (0, h - x.shape[1]), (0, 0), (0, 0)))
    return np.concatenate([pad(a), np.zeros((a.shape[0], h, gap, 3), np.uint8), pad(b)], axis=2)


def save_gif(frames, path: str | Path, fps: float = 8.0, scale: int = 4,
             overlay: Callable | None = None, loop: int = 0) -> Path:
    """Write an animated GIF; returns the path.  ``fps`` in (0, 50]."""
    from PIL import Image, ImageDraw

    if not 0 < fps <= 50:
        raise ValueError(f"fps={fps} must be in (0, 50]")
    arr = upscale(_as_frames(frames), scale)
    images = []
    for t, f in enumerate(arr):
        im = Image.fromarray(f)
        if overlay is not None:
            overlay(t, ImageDraw.Draw(im), im.size)
        images.append(im.convert("P", palette=Image.ADAPTIVE))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".gif")
    os.close(fd)
    images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=loop)
    os.chmod(tmp, 0o644)  # mkstemp creates 0600
    os.replace(tmp, path)
    return path


def text_overlay(lines: Sequence[str], colour=(255, 255, 255)) -> Callable:
    """An ``overlay`` that writes ``lines[t]`` in the top-left corner of frame ``t``."""
    def draw(t, d, size):
        if t < len(lines) and lines[t]:
            d.text((2, 1), str(lines[t]), fill=(0, 0, 0))
            d.text((1, 0), str(lines[t]), fill=colour)
    return draw


def episode_frames(seed: int, biome: str, subgoal: str, steps: int, size: int, map_scale: int):
    """Roll the scripted context policy (``context_data.scripted_action``) in a fresh
    default world; -> (first-person ``[T, size, size, 3]``, top-down ``[T, S, S, 3]``,
    action names ``[T]``)."""
    import jax
    import jax.numpy as jnp

    from envs import actions as A, env as env_lib, render, tasks
    from envs.types import StaticEnvParams
    from moec_jax.nets import context_data as cd

    sp, rp = StaticEnvParams(), render.RenderParams(width=size, height=size)
    params = tasks.task_params("wooden_pickaxe", biome=biome)
    sg = jnp.int32(cd.SUBGOALS.index(subgoal))

    def run(key):
        state, _ = env_lib.reset(key, params, sp)

        def body(s, k):
            ka, ks = jax.random.split(k)
            a = cd.scripted_action(ka, s, sg, eps=0.1)
            out = (render.render(s, params, sp, rp), render.top_down(s, sp, map_scale), a)
            return env_lib.step(ks, s, a, params, sp)[0], out

        return jax.lax.scan(body, state, jax.random.split(key, steps))[1]

    fp, td, acts = jax.jit(run)(jax.random.PRNGKey(seed))
    return np.asarray(fp), np.asarray(td), [A.ACTION_NAMES[int(a)] for a in np.asarray(acts)]


def main(argv=None) -> int:
    import argparse

    from envs.types import BIOMES
    from moec_jax.nets.context_data import SUBGOAL_TARGETS

    surface = [s for s, (band, _) in SUBGOAL_TARGETS.items() if band == "surface"]
    ap = argparse.ArgumentParser(description="GIF of a scripted episode: first-person view | top-down map.")
    ap.add_argument("--out", default="docs/episode.gif")
    ap.add_argument("--biome", default="forest", choices=BIOMES)
    ap.add_argument("--subgoal", default="log", choices=surface)
    ap.add_argument("--steps", type=int, default=48)
    ap.add_argument("--size", type=int, default=64, choices=(32, 48, 64, 96, 128))
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if not 1 <= a.steps <= 2000:
        ap.error(f"--steps={a.steps} must be in [1, 2000]")
    from moec_jax.infra import checks
    try:
        checks.writable_file(a.out, "--out", suffix=".gif")
        checks.seed(a.seed)
    except ValueError as e:
        ap.error(str(e))
    fp, td, acts = episode_frames(a.seed, a.biome, a.subgoal, a.steps, a.size, 2)
    frames = side_by_side(upscale(fp, 2), td)
    save_gif(frames, a.out, fps=6, scale=2, overlay=text_overlay(acts))
    print(f"[video] {a.steps} frames -> {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
