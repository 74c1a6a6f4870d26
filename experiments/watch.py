"""Watch a trained controller: roll it out in one world and write a GIF (and an MP4) with an overlay.

    python -m experiments.watch RUN_OR_CHECKPOINT [--task NAME] [--biome B] [--out PATH] [--steps N]
        [--seed S] [--judge rule|none] [--greedy] [--size PX] [--fps F] [--every K] [--mp4 PATH]

``RUN_OR_CHECKPOINT`` is either

* a base-controller checkpoint (a directory with ``manifest.json``, e.g. ``moec_jax/checkpoints/backbone``,
  written by ``experiments.build.recipe``): the base controller is watched with an **empty** expert
  memory, so every motor subgoal is served by the base head and every craft / smelt / place / equip
  subgoal by the macro executor (routing, and so the encoder, cannot change what it does; the cheap
  ``symbolic`` encoder is used); or
* a MoEC run directory (``runs/<name>/``, holding ``results.json`` or ``moec_state``): the adapted
  controller and its expert memory from ``experiments.rundir.load_run_controller(run_dir)``.

The rollout is the controller's own step (``moec_jax.control.controller.step``: plan pointer, routing at
subgoal start, routed head or macro, failure detection, and the judge with replanning when
``--judge rule``) in a jitted ``lax.scan`` that also renders the first-person view and the top-down
map of each step; it runs in chunks until the episode ends or ``--steps``.  Each frame shows the
first-person view | the map, and under them the step, the task, the current subgoal with its count,
who acts (``base head``, ``expert #k``, ``macro executor``) and the latest subgoal outcomes
(done, failed with the judge's verdict, task solved / died / out of time).

Writes ``--out`` (GIF, default ``runs/watch/<task>.gif``) with ``experiments.save_gif``, and an
MP4 when ``--mp4 PATH`` is given and ``imageio`` with ``imageio-ffmpeg`` is installed; prints a JSON
summary (steps, success, subgoal outcomes, experts used, file sizes).

    python -m experiments.watch --scripted [--out docs/episode.gif] [--biome B] [--subgoal S] [--steps N]
        [--size PX] [--seed S]

writes a GIF of the scripted context policy (``moec_jax.nets.context_data.scripted_action``) in a fresh
world instead: first-person view | top-down map, the action under each frame (the README's episode GIF).

The GIF helpers (:func:`save_gif`, :func:`upscale`, :func:`side_by_side`, :func:`text_overlay`) are
host-side only (Pillow) and write atomically.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import content, render as render_lib, tasks as task_lib
from envs.types import BIOMES
from moec_jax.infra import checks
from moec_jax.control import controller as C
from moec_jax.scripted.plans import row_text
from moec_jax.nets import encoder as enc_lib
from moec_jax.core import memory as mem_lib
from moec_jax.scripted import planner, teacher as teacher_lib

BAND = 44  # text rows under the pictures, in frame pixels (before upscaling)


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


class WatchError(ValueError):
    """A path that is neither a checkpoint nor a run directory, or a run that cannot be loaded."""


def is_run_dir(path: str | Path) -> bool:
    p = Path(path)
    return "moec_state" in p.parts or (p / "results.json").exists() or (p / "moec_state").exists()


def check_path(path: str | Path) -> str:
    """``"run"`` or ``"checkpoint"``; raises :class:`WatchError` for anything else."""
    p = Path(path)
    if not p.exists():
        raise WatchError(f"{str(p)!r} does not exist (give a checkpoint such as moec_jax/checkpoints/backbone or a "
                         "MoEC run directory runs/<name>/)")
    if is_run_dir(p):
        return "run"
    if (p / "manifest.json").exists():
        return "checkpoint"
    raise WatchError(f"{str(p)!r} is neither a checkpoint (no manifest.json) nor a MoEC run directory "
                     "(no results.json or moec_state)")


def load_controller(path: str | Path, greedy: bool = False):
    """-> (ControllerSpec, ControllerParams, ExpertMemory, description) for a checkpoint or a run dir."""
    p = Path(path)
    if check_path(p) == "run":
        run_dir = p if "moec_state" not in p.parts else Path(*p.parts[:p.parts.index("moec_state")])
        try:
            from experiments.rundir import load_run_controller
        except ImportError as e:
            raise WatchError(f"{str(p)!r} is a MoEC run directory, but experiments.rundir.load_run_controller "
                             f"is not available ({e}); watch a checkpoint instead, e.g. moec_jax/checkpoints/backbone") from e
        spec, cp, memory = load_run_controller(run_dir)
        if greedy:
            spec = dataclasses.replace(spec, greedy=True)
        n = int(np.asarray(memory.valid).sum())
        return spec, cp, memory, f"MoEC run {run_dir} ({n} experts in memory)"
    from moec_jax.nets.pretrained import load_pretrained

    policy, params = load_pretrained(p)
    return base_controller(policy, params, greedy, f"base controller {p} (empty memory)")


def base_controller(policy, params: dict, greedy: bool = False, what: str = "base controller (empty memory)"):
    """(spec, params, empty memory, description) for a base policy ``{"backbone", "head"}``: every motor
    subgoal goes to the base head (nothing to route to, so the cheap symbolic encoder is used)."""
    from moec_jax.core.config import MoECConfig

    spec = C.ControllerSpec(sp=policy.sp, net=policy, encoder="symbolic", moec=MoECConfig(capacity=1),
                            max_routes=1, greedy=greedy)
    d = spec.enc_cfg.embed_dim
    cp = C.ControllerParams(backbone=params["backbone"], base_head=params["head"],
                            encoder=enc_lib.init_symbolic(jax.random.PRNGKey(0), d))
    memory = mem_lib.create_memory(spec.moec.capacity, params["head"], d)
    return spec, cp, memory, what


def make_chunk(spec: C.ControllerSpec, cp, memory, params, judge, chunk: int, size: int, map_scale: int):
    """Jitted ``(key, carry) -> (carry, per-step record of world 0)`` for ``chunk`` controller steps."""
    rp = render_lib.RenderParams(width=size, height=size)
    sp = spec.sp

    def body(c, k):
        s0 = jax.tree.map(lambda x: x[0], c.state)
        fp = render_lib.render(s0, jax.tree.map(lambda x: x[0], params), sp, rp)
        td = render_lib.top_down(s0, sp, map_scale)
        new, tr = C.step(k, c, params, cp, memory, spec, judge)
        ptr = tr["ptr"][0]
        row = teacher_lib.plan_row(c.plan[0], ptr, c.plan_len[0])
        s1 = jax.tree.map(lambda x: x[0], new.state)
        rec = {"fp": fp, "td": td, "expert": tr["expert"][0], "ptr": ptr, "plan_len": c.plan_len[0], "row": row,
               "measure": task_lib.subgoal_measure(s1, row), "failed": tr["failed"][0], "psi": tr["psi"][0],
               "live": tr["live"][0], "done": new.done[0], "success": new.success[0], "health": s1.health,
               "step": s1.step}
        return new, rec

    return jax.jit(lambda key, carry: jax.lax.scan(body, carry, jax.random.split(key, chunk)))


def rollout(spec, cp, memory, task: str, *, biome: str | None = None, seed: int = 0, steps: int = 300,
            judge: str = "rule", size: int = 96, map_scale: int | None = None, chunk: int = 64, tail: int = 12,
            initial_state=None, log=print) -> dict:
    """Run the controller on ``task`` in one world until it ends (plus ``tail`` frames) or ``steps``.

    ``initial_state``: an optional unbatched ``EnvState`` to start from (else a fresh world from
    ``seed``).  Returns host arrays ``fp [T, size, size, 3]``, ``td [T, S, S, 3]`` and the per-step
    records of :func:`make_chunk`, cut to the frames shown.
    """
    from moec_jax.control.judge import JudgeCallback, default_replanner, make_judge

    t = task_lib.get_task(task)
    if biome is not None and biome not in BIOMES:
        raise content.unknown_name_error("biome", biome, BIOMES)
    sp = spec.sp
    map_scale = map_scale or max(1, size // sp.size)
    params = task_lib.stack_params([task_lib.task_params(t, biome=biome)])
    plan = planner.plan_task(t)
    rows, n = planner.plan_array(plan)
    rows, lens = jnp.asarray(rows)[None], jnp.asarray([n], jnp.int32)
    d = spec.enc_cfg.embed_dim
    if initial_state is None:
        carry = jax.jit(lambda k: C.init_carry(k[None], params, rows, lens, spec, d))(jax.random.PRNGKey(seed))
    else:
        from envs import env as env_lib, observation

        def from_state(s):
            obs = observation.observe(s, jax.tree.map(lambda x: x[0], params), sp, env_lib.place_cell(s)[1])
            batch = lambda t: jax.tree.map(lambda x: x[None], t)  # noqa: E731
            return C.carry_from_states(batch(s), batch(obs), params, rows, lens, spec, d)

        carry = jax.jit(from_state)(initial_state)
    cb = JudgeCallback(make_judge("rule"), sp, replan=default_replanner) if judge == "rule" else None
    chunk = max(1, min(chunk, steps + tail))
    fn = make_chunk(spec, cp, memory, params, cb, chunk, size, map_scale)
    key = jax.random.PRNGKey(seed + 1)
    recs, done_at, t0 = [], None, time.perf_counter()
    total = 0
    while total < steps + tail:
        key, k = jax.random.split(key)
        carry, rec = fn(k, carry)
        rec = jax.device_get(rec)
        recs.append(rec)
        total += chunk
        if done_at is None and rec["done"].any():
            done_at = total - chunk + int(np.argmax(rec["done"]))
        log(f"[watch] {total} steps ({time.perf_counter() - t0:.0f}s)" + (" - episode over" if done_at is not None else ""))
        if done_at is not None and total >= done_at + 1 + tail:
            break
        if done_at is None and total >= steps:
            break
    out = {k: np.concatenate([r[k] for r in recs]) for k in recs[0]}
    end = min(len(out["fp"]), (done_at + 1 + tail) if done_at is not None else steps)
    out = {k: v[:end] for k, v in out.items()}
    out.update(task=t.name, plan=[str(g) for g in plan], done_at=done_at, judge_calls=cb.calls if cb else 0)
    return out


def expert_text(code: int, memory) -> str:
    if code == C.BASE:
        return "base head"
    if code == C.MACRO:
        return "macro executor"
    g = int(np.asarray(memory.g)[code]) if 0 <= code < memory.g.shape[0] else -1
    return f"expert #{code}" + (f" ({content.TAG_NAMES[g]})" if 0 <= g < content.NUM_TAGS else "")


def annotate(rec: dict, memory) -> tuple[list[list[tuple[str, tuple]]], dict]:
    """Overlay lines per frame ``[(text, colour), ...]`` and a summary of the outcomes."""
    T = len(rec["fp"])
    events: list[tuple[str, tuple]] = []
    frames, outcomes = [], []
    used: dict[str, int] = {}
    reported: set[int] = set()
    for i in range(T):
        step = int(rec["step"][i])
        row, ptr, n = rec["row"][i], int(rec["ptr"][i]), int(rec["plan_len"][i])
        if ptr < 0:  # replanned: a new plan's subgoals
            reported.clear()
        elif ptr < n and int(rec["measure"][i]) >= int(row[2]) and ptr not in reported and bool(rec["live"][i]):
            reported.add(ptr)  # the subgoal holds after this step
            events.append((f"done: {row_text(row)} @{step}", (120, 240, 120)))
            outcomes.append({"step": step, "subgoal": row_text(row), "outcome": "done"})
        if bool(rec["failed"][i]):
            psi = int(rec["psi"][i])
            verdict = {0: "planning error -> replan", 1: "control error"}.get(psi, "not judged")
            events.append((f"FAILED: {row_text(row)} @{step} ({verdict})", (255, 110, 110)))
            outcomes.append({"step": step, "subgoal": row_text(row), "outcome": "failed", "psi": psi})
        live = bool(rec["live"][i])
        who = expert_text(int(rec["expert"][i]), memory) if live else "-"
        if live:
            used[who] = used.get(who, 0) + 1
        ended = bool(rec["done"][i]) and (i == 0 or not bool(rec["done"][i - 1]))
        if ended:
            end = "TASK SOLVED" if bool(rec["success"][i]) else ("died" if float(rec["health"][i]) <= 0 else "out of time")
            events.append((f"{end} @{step}", (255, 230, 90) if bool(rec["success"][i]) else (255, 110, 110)))
            outcomes.append({"step": step, "outcome": end})
        if ptr < 0:
            goal = "replanning"
        elif ptr >= n:
            goal = f"plan done ({n}/{n})"
        else:
            goal = f"subgoal {ptr + 1}/{n}: {row_text(row)} ({min(int(rec['measure'][i]), int(row[2]))}/{int(row[2])})"
        lines = [(f"t={step}  {rec['task']}  hp {float(rec['health'][i]):.0f}", (235, 235, 235)),
                 (goal, (255, 230, 140)), (f"acting: {who}", (150, 200, 255))]
        frames.append(lines + events[-2:])
    summary = {"steps_shown": T, "done_at_step": int(rec["step"][rec["done_at"]]) if rec["done_at"] is not None else None,
               "success": bool(rec["success"][-1]), "outcomes": outcomes, "acting_steps": used,
               "judge_calls": rec["judge_calls"], "plan": rec["plan"]}
    return frames, summary


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


def compose(rec: dict) -> np.ndarray:
    """``[T, H + BAND, W, 3]`` uint8: first-person | map, with a black text band below."""
    pics = side_by_side(rec["fp"], rec["td"])
    band = np.zeros((pics.shape[0], BAND, pics.shape[2], 3), np.uint8)
    return np.concatenate([pics, band], axis=1)


def write_video(frames: np.ndarray, lines, out: str | Path, fps: float = 8.0, scale: int = 2, every: int = 1,
                mp4: str | Path | None = None) -> dict:
    """GIF (``save_gif`` with a per-frame text overlay) and optionally an MP4; returns paths and sizes."""
    frames, lines = frames[::every], lines[::every]
    top = (frames.shape[1] - BAND) * scale + 2
    font = _font(6 * scale)
    lh = 5 * scale + 2

    def overlay(t, draw, size):
        for j, (text, colour) in enumerate(lines[t]):
            draw.text((4, top + j * lh), text, fill=colour, font=font)

    gif = save_gif(frames, out, fps=fps, scale=scale, overlay=overlay)
    info = {"gif": str(gif), "gif_bytes": gif.stat().st_size, "frames": int(frames.shape[0])}
    if mp4:
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            info["mp4"] = "skipped: pip install imageio imageio-ffmpeg"
            return info
        from PIL import Image, ImageDraw

        with imageio.get_writer(str(mp4), fps=fps, macro_block_size=1) as w:
            for t, f in enumerate(upscale(frames, scale)):
                im = Image.fromarray(f)
                overlay(t, ImageDraw.Draw(im), im.size)
                w.append_data(np.asarray(im))
        info.update(mp4=str(mp4), mp4_bytes=Path(mp4).stat().st_size)
    return info


def watch(path, task: str = "wooden_pickaxe", out: str | Path | None = None, *, biome: str | None = None,
          steps: int = 300, seed: int = 0, judge: str = "rule", greedy: bool = False, size: int = 96,
          fps: float = 8.0, every: int = 1, mp4=None, initial_state=None, controller=None, log=print) -> dict:
    """The whole command; returns the summary (also what ``main`` prints).  ``controller``: an already
    loaded ``load_controller(path)`` result."""
    spec, cp, memory, what = controller or load_controller(path, greedy=greedy)
    log(f"[watch] {what}; task {task}")
    rec = rollout(spec, cp, memory, task, biome=biome, seed=seed, steps=steps, judge=judge, size=size,
                  initial_state=initial_state, log=log)
    lines, summary = annotate(rec, memory)
    out = out or Path("runs") / "watch" / f"{task}.gif"
    summary.update(controller=what, task=task, seed=seed, biome=biome,
                   **write_video(compose(rec), lines, out, fps=fps, every=every, mp4=mp4))
    return summary


def scripted_main(argv) -> int:
    """``--scripted``: a GIF of a scripted episode (first-person view | top-down map)."""
    from moec_jax.nets.context_data import SUBGOAL_TARGETS

    surface = [s for s, (band, _) in SUBGOAL_TARGETS.items() if band == "surface"]
    ap = argparse.ArgumentParser(prog="python -m experiments.watch --scripted",
                                 description="GIF of a scripted episode: first-person view | top-down map.")
    ap.add_argument("--out", default="docs/episode.gif")
    ap.add_argument("--biome", default="forest", choices=BIOMES)
    ap.add_argument("--subgoal", default="log", choices=surface)
    ap.add_argument("--steps", type=int, default=48)
    ap.add_argument("--size", type=int, default=64, choices=(32, 48, 64, 96, 128))
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if not 1 <= a.steps <= 2000:
        ap.error(f"--steps={a.steps} must be in [1, 2000]")
    try:
        checks.writable_file(a.out, "--out", suffix=".gif")
        checks.seed(a.seed)
    except ValueError as e:
        ap.error(str(e))
    fp, td, acts = episode_frames(a.seed, a.biome, a.subgoal, a.steps, a.size, 2)
    frames = side_by_side(upscale(fp, 2), td)
    save_gif(frames, a.out, fps=6, scale=2, overlay=text_overlay(acts))
    print(f"[watch] {a.steps} frames -> {a.out}")
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--scripted" in argv:
        return scripted_main([x for x in argv if x != "--scripted"])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("path", metavar="RUN_OR_CHECKPOINT")
    ap.add_argument("--task", default="wooden_pickaxe")
    ap.add_argument("--biome", default=None, choices=BIOMES)
    ap.add_argument("--out", default=None, help="GIF path (default runs/watch/<task>.gif)")
    ap.add_argument("--mp4", default=None, help="also write an MP4 here (needs imageio-ffmpeg)")
    ap.add_argument("--steps", type=int, default=300, help="at most this many controller steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--judge", default="rule", choices=("rule", "none"))
    ap.add_argument("--greedy", action="store_true", help="arg-max actions instead of sampling")
    ap.add_argument("--size", type=int, default=96, help="first-person frame size in pixels")
    ap.add_argument("--fps", type=float, default=8.0)
    ap.add_argument("--every", type=int, default=1, help="keep every K-th frame (smaller GIF)")
    a = ap.parse_args(argv)
    try:
        task_lib.get_task(a.task)
        for name, lo, hi in (("steps", 1, 100000), ("size", 16, 256), ("every", 1, 100)):
            if not lo <= getattr(a, name) <= hi:
                raise ValueError(f"--{name}={getattr(a, name)} must be in [{lo}, {hi}]")
        if not 0 < a.fps <= 50:
            raise ValueError(f"--fps={a.fps} must be in (0, 50]")
        checks.seed(a.seed)
        checks.writable_file(a.out or f"runs/watch/{a.task}.gif", "--out", suffix=".gif")
        if a.mp4:
            checks.writable_file(a.mp4, "--mp4", suffix=".mp4")
        controller = load_controller(a.path, greedy=a.greedy)  # before any compile
    except (KeyError, ValueError) as e:
        ap.error(str(e).strip('"'))
    log = lambda s: print(s, file=sys.stderr)  # noqa: E731
    summary = watch(a.path, a.task, a.out, biome=a.biome, steps=a.steps, seed=a.seed, judge=a.judge,
                    greedy=a.greedy, size=a.size, fps=a.fps, every=a.every, mp4=a.mp4, controller=controller, log=log)
    print(json.dumps(summary, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
