"""The controller scan: plans executed across vmapped worlds with memory-routed heads (Sec. 3.1-3.3).

One jitted ``lax.scan`` (the caller jits :func:`run`) advances ``N`` worlds, each
with its own task, plan and subgoal pointer.  Per step and world:

1. the plan pointer moves past subgoals that hold (``tasks.subgoal_done``);
2. the context clip (last 16 frames or symbolic feature rows, App. A.2) is pushed;
3. worlds that start a motor subgoal are routed (Sec. 3.2: "when subgoal g_i
   begins"), at most ``max_routes`` per step: z = f_enc(clip), two-stage routing
   (Eq. 3-7) over the frozen memory, fallback to the base head;
4. an action is sampled from the routed head on the frozen backbone (Eq. 11), or
   taken by the macro executor for craft / smelt / place / equip subgoals;
5. the world steps; failure detection (App. A.3) runs, and only on steps where some
   world failed the judge is called on the host (Sec. 3.3, Eq. 8), which labels psi
   and, for planning errors (psi = 0), replans from the current inventory.

The same function serves evaluation (memory frozen, nothing learnt) and adaptation
data collection (the last control-failure state of every world is kept in the
carry).  With ``ControllerSpec.policy="teacher"`` the scripted teacher replaces the
learned heads (a reference and a test of the plumbing).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import env as env_lib, render as render_lib, tasks as task_lib
from envs.types import AGENT_FEATURES, EnvParams, EnvState, Observation, StaticEnvParams
from moec_jax.nets import clips as clip_lib
from moec_jax.nets import encoder as enc_lib, features
from moec_jax.control import failure
from moec_jax.scripted import dagger, macro as macro_lib, teacher as teacher_lib
from moec_jax.core import routing
from moec_jax.core.config import MoECConfig
from moec_jax.scripted import plans
from moec_jax.core.memory import ExpertMemory
from moec_jax.nets.networks import Policy
from moec_jax.rl.rollout import track_outcome
from moec_jax.rl import sampling

PyTree = Any
BASE, MACRO = -1, -2  # expert codes in the trace besides memory slots
CLIP_RENDERS = ("every_step", "routed")
_IS_DAY = AGENT_FEATURES.index("is_day")


@dataclass(frozen=True)
class ControllerSpec:
    """Static description of a controller run (hashable: a static jit argument).

    encoder: ``"symbolic"`` (cheap, from observations) or ``"clip"`` (rendered frames,
    :mod:`moec_jax.nets.encoder`); policy: ``"heads"`` (routed heads) or ``"teacher"``;
    max_routes: routing decisions per step (static M of ``routing.route_decisions``);
    greedy: take the arg-max action instead of sampling; fail_capacity: control-failure snapshots
    kept per episode (``ControllerCarry.fail_state``); head_tile: worlds per tile when the routed
    memory heads are applied (``routing.apply_grouped``; a speed knob, not a result-changing one);
    clip_render (``encoder="clip"`` only): ``"every_step"`` renders every world's frame every step
    (App. A.2's clip exactly), ``"routed"`` keeps the last 16 *poses* (agent cell, yaw, pitch, time of
    day, mobs) and renders the 16 frames only for the worlds routed on a step, from the current
    blocks (a block mined or placed in the last 16 steps shows in its present state in every frame;
    ``benchmarks.equivalence.clip_fidelity`` measures how far such clips are from exact ones in the encoder's space).
    copies: the world batch ``N`` is ``copies`` copies of ``N / copies`` worlds (row ``r`` is world
    ``r % (N / copies)`` of copy ``r // (N / copies)``) that share their randomness: every copy of a world
    draws that world's action noise and env keys, and each copy routes at most ``max_routes`` worlds per
    step of its own.  Copies that differ only in their memory mask (``ControllerCarry.slot_mask``: the
    ablation variants of Table 2 and Fig. 3, the base controller as the empty mask) then run in one scan,
    and each copy plays the episode a separate run of ``N / copies`` worlds would (issue #18) up to float
    rounding: the network and encoder see a batch ``copies`` times larger, which a backend may round
    differently (on XLA's CPU backend the tests and the default preset's evaluations are bitwise equal).
    worlds: the episode's whole world count when this batch holds only some of its worlds (the live ones,
    ``Pipeline.episode``'s compaction; their indices in ``ControllerCarry.world``); 0: the batch is the whole
    episode.  Action noise and env keys are drawn for all ``worlds`` and each row takes its world's, so a
    world plays the same episode whichever other worlds share its batch.
    record_starts: the carry holds a subgoal-start snapshot per world (``ControllerCarry.start_state``), taken
    at the routing step of the first subgoal equal to its ``start_want`` row (the expert learner's start
    states, ``moec_jax.adapt.starts``; issue #43).
    trail_len / trail_stride (needs ``record_starts``; 0: off): after that start, while the world still acts on
    the row, the carry keeps its last ``trail_len`` states at steps that are multiples of ``trail_stride``
    (``ControllerCarry.trail_state``) and records how the subgoal's segment ended (``seg_ok``: the subgoal was
    done; or a failure on it, or the episode's end): states part-way along the controller's own successful
    segments, the reverse-curriculum starts of ``adapt.ppo_trail_slots`` (ours, not the paper's).
    """

    sp: StaticEnvParams = StaticEnvParams()
    net: Policy = Policy()
    moec: MoECConfig = MoECConfig()
    encoder: str = "clip"
    enc_cfg: enc_lib.EncoderConfig = enc_lib.EncoderConfig()
    render: render_lib.RenderParams = render_lib.RenderParams()
    failure: failure.FailureConfig = field(default_factory=failure.FailureConfig)
    policy: str = "heads"
    max_routes: int = 16
    greedy: bool = False
    head_tile: int = 8
    clip_render: str = "routed"
    fail_capacity: int = 128
    copies: int = 1
    worlds: int = 0
    record_starts: bool = False
    trail_len: int = 0
    trail_stride: int = 32

    def __post_init__(self):
        if self.encoder not in enc_lib.ENCODERS:
            raise ValueError(f"encoder={self.encoder!r} must be one of {enc_lib.ENCODERS}")
        if self.policy not in ("heads", "teacher"):
            raise ValueError(f"policy={self.policy!r} must be 'heads' or 'teacher'")
        if self.max_routes < 1:
            raise ValueError(f"max_routes={self.max_routes} must be >= 1")
        if self.clip_render not in CLIP_RENDERS:
            raise ValueError(f"clip_render={self.clip_render!r} must be one of {CLIP_RENDERS}")
        if self.head_tile < 1:
            raise ValueError(f"head_tile={self.head_tile} must be >= 1")
        if self.fail_capacity < 1:
            raise ValueError(f"fail_capacity={self.fail_capacity} must be >= 1")
        if self.copies < 1:
            raise ValueError(f"copies={self.copies} must be >= 1")
        if self.copies > 1 and self.policy != "heads":
            raise ValueError(f"copies={self.copies} needs policy='heads' (the teacher draws its own per-world keys)")
        if self.worlds < 0 or self.worlds % self.copies:
            raise ValueError(f"worlds={self.worlds} must be 0 or a positive multiple of copies={self.copies}")
        if self.trail_len < 0 or self.trail_stride < 1:
            raise ValueError(f"trail_len={self.trail_len} must be >= 0 and trail_stride={self.trail_stride} >= 1")
        if self.trail_len and not self.record_starts:
            raise ValueError(f"trail_len={self.trail_len} needs record_starts (a trail follows a subgoal start)")
        if self.worlds and self.policy != "heads":
            raise ValueError(f"worlds={self.worlds} needs policy='heads' (the teacher draws its own per-world keys)")


@struct.dataclass
class ControllerParams:
    """Frozen parameters: backbone phi, base head pi_base, encoder params (of ``spec.encoder``)."""

    backbone: PyTree
    base_head: PyTree
    encoder: PyTree


@struct.dataclass
class ControllerCarry:
    """Scan carry for ``N`` worlds (leading axis ``[N]`` on every field).

    plan ``[N, P, 3]`` i32, plan_len, ptr i32; macro MacroState; route RouteCache
    (k* and fallback of the current subgoal); pending bool worlds whose subgoal started
    but that were not routed yet (more than ``max_routes`` started on one step); clip ``[N, 16, ...]`` a ring of the
    last 16 frames (``clips.ring_push``; the encoder's order by :func:`context_clip`): RGB frames (uint8), pose rows
    (i32, ``clip_render="routed"``) or ``features.SymbolicFrame`` s; clip_at ``[N]`` i32 the ring slot the next frame
    goes to; z ``[N, D]`` the context embedding at the current subgoal's
    start; tracker FailureTracker; done / success bool, steps i32 (frozen at the first
    done), ret f32 episode return; failures / planning / control i32 counts;
    fail_state EnvState ``[C]``: a ring buffer of *every* control-failure snapshot (C_fail) of the
    episode (``spec.fail_capacity`` = C; past C failures the oldest are overwritten), with fail_row
    ``[C, 3]`` its subgoal g_i, fail_z ``[C, D]`` its context embedding z_i (for growth, Sec. 3.3),
    fail_world ``[C]`` i32 the world it happened in, and fail_n i32 (no batch axis) the number of
    control failures so far (entries ``[0, min(fail_n, C))`` are filled); slot_z_sum ``[K, D]`` f32 / slot_z_n ``[K]`` i32 the sum and count of the
    contexts each memory slot was routed in (folded into z_bar after the episode, Eq. 23);
    teacher TeacherState when ``spec.policy == "teacher"`` (else None); slot_mask ``[N, K]`` bool the
    memory slots each world may be routed to (on top of ``memory.valid``; None: every live slot); world
    ``[N]`` i32 each row's index among the episode's ``spec.worlds`` worlds (None: row r is world r).
    With ``spec.record_starts`` (else None): start_want ``[N, 3]`` i32 the subgoal row whose start to snapshot
    (-1: none), start_state EnvState ``[N]`` the world at the routing step of the first subgoal equal to it
    (where its key z was taken; zeros until then), start_z ``[N, D]`` that key, start_at ``[N]`` i32 the
    world's step counter there (-1: not reached yet).
    With ``spec.trail_len`` K > 0 (else None), after that start: trail_state EnvState ``[N, K]`` a ring of the
    world's states at steps that are multiples of ``spec.trail_stride`` while it still acts on the row (slot
    ``j % K`` holds the j-th), trail_at ``[N, K]`` i32 their step counters (-1: empty), trail_n ``[N]`` i32 how
    many were taken; seg_over ``[N]`` bool the segment has ended: its subgoal was done (seg_ok ``[N]`` bool), or
    a failure was detected on it (from the start step on), or the episode ended; seg_end ``[N]`` i32 the step it
    ended at (-1 while open).
    """

    state: EnvState
    obs: Observation
    plan: jax.Array
    plan_len: jax.Array
    ptr: jax.Array
    macro: macro_lib.MacroState
    route: routing.RouteCache
    pending: jax.Array
    clip: Any
    clip_at: jax.Array
    z: jax.Array
    tracker: failure.FailureTracker
    done: jax.Array
    success: jax.Array
    steps: jax.Array
    ret: jax.Array
    failures: jax.Array
    planning: jax.Array
    control: jax.Array
    fail_state: EnvState
    fail_row: jax.Array
    fail_z: jax.Array
    fail_world: jax.Array
    fail_n: jax.Array
    slot_z_sum: jax.Array
    slot_z_n: jax.Array
    teacher: Any = None
    slot_mask: Any = None
    world: Any = None
    start_want: Any = None
    start_state: Any = None
    start_z: Any = None
    start_at: Any = None
    trail_state: Any = None
    trail_at: Any = None
    trail_n: Any = None
    seg_over: Any = None
    seg_ok: Any = None
    seg_end: Any = None


# Carry fields of the whole episode (no world axis): the failure buffer and the per-slot context sums.
EPISODE_FIELDS = ("fail_state", "fail_row", "fail_z", "fail_world", "fail_n", "slot_z_sum", "slot_z_n")


def _routed_clips(spec: ControllerSpec) -> bool:
    return spec.encoder == "clip" and spec.clip_render == "routed"


def _frame(state: EnvState, obs: Observation, params: EnvParams, spec: ControllerSpec) -> jax.Array:
    if _routed_clips(spec):
        return pose_row(state)
    if spec.encoder == "clip":
        return render_lib.render(state, params, spec.sp, spec.render)
    return features.symbolic_frame(obs)  # the features are computed at routing only (features.frame_features)


def context_clip(carry: ControllerCarry, spec: ControllerSpec, rows=None):
    """The clips of worlds ``rows`` (i32 ``[m]``; None: all) oldest frame first, as the encoder reads them:
    ``[m, 16, F]`` f32 symbolic features, ``[m, 16, H, W, 3]`` uint8 frames (``clip_render="every_step"``), or
    ``[m, 16, F]`` i32 pose rows (``"routed"``: :func:`render_clip` makes their frames)."""
    take = (lambda x: x) if rows is None else (lambda x: x[rows])  # noqa: E731
    clip = clip_lib.ring_clip(jax.tree.map(take, carry.clip), take(carry.clip_at))
    if spec.encoder == "symbolic":
        return jax.vmap(jax.vmap(features.frame_features))(clip)
    return clip


def pose_row(state: EnvState) -> jax.Array:
    """What a frame needs besides the present blocks, as one i32 row ``[6 + 4 M + 10]``: the agent's
    cell (3), yaw, pitch, time of day, the M mob kinds and M mob cells (``M = mob_capacity``), then an
    undo record of the only two cells a step can change (``envs.env``: mining changes the attack
    target, placing the place cell): each cell (3) and its block id, then the heightmap of their two
    columns, all read in this (pre-step) state."""
    m = state.mobs
    cells = jnp.stack([env_lib.attack_target(state)[0], env_lib.place_cell(state)[0]])
    cells = jnp.clip(cells, 0, jnp.array(state.blocks.shape) - 1)
    ids = state.blocks[cells[:, 0], cells[:, 1], cells[:, 2]]
    hm = state.heightmap[cells[:, 0], cells[:, 2]]
    undo = jnp.concatenate([jnp.concatenate([cells, ids[:, None].astype(jnp.int32)], 1).reshape(-1), hm])
    return jnp.concatenate([state.pos, jnp.stack([state.yaw, state.pitch, state.time]), m.kind,
                            m.pos.reshape(-1), undo]).astype(jnp.int32)


def posed(state: EnvState, row: jax.Array) -> EnvState:
    """``state``'s blocks and heightmap seen with the pose (agent, time, mobs) of ``pose_row`` ``row``."""
    m = state.mobs
    k = m.kind.shape[0]
    mobs = m.replace(kind=row[6:6 + k].astype(m.kind.dtype),
                     pos=row[6 + k:6 + 4 * k].reshape(k, 3).astype(m.pos.dtype))
    return state.replace(pos=row[:3].astype(state.pos.dtype), yaw=row[3].astype(state.yaw.dtype),
                         pitch=row[4].astype(state.pitch.dtype), time=row[5].astype(state.time.dtype), mobs=mobs)


def clip_grids(state: EnvState, poses: jax.Array):
    """``(blocks [16, X, Y, Z], heightmap [16, X, Z])``: each frame's grid of one world's pose clip ``poses [16, F]``
    (oldest first; the newest is ``state``'s).  Frame t's grid is ``state``'s with the undo records of rows
    ``t .. 14`` written back, newest first, so that at a cell several records name the oldest one's value wins
    (and within a row, the attack cell's): every frame's writes are made in one scatter of unique cells into 16
    copies of the grid, not by a scan that emits a grid per step (``tests/moec_jax/test_controller.py`` checks them
    against that scan)."""
    T = poses.shape[0]
    _, Y, Z = state.blocks.shape
    u = poses[:, -10:]
    rec = u[:, :8].reshape(T, 2, 4)
    cells, ids, hm = rec[..., :3].reshape(2 * T, 3), rec[..., 3].reshape(2 * T), u[:, 8:].reshape(2 * T)
    r = jnp.arange(2 * T) // 2  # record k = 2 r + i: row r's cell i; a smaller k wins where two name one cell
    t = jnp.arange(T)[:, None]
    writes = (r[None] >= t) & (r[None] <= T - 2)  # [T, 2T]: frame t takes rows t .. T-2 (row T-1: the state itself)
    earlier = jnp.arange(2 * T)[:, None] < jnp.arange(2 * T)[None]  # [k', k]: k' < k

    def scatter(grid, target, vals):  # grid [...] -> [T, ...] with each frame's winning writes
        flat = grid.reshape(-1)
        lose = jnp.any((target[:, None] == target[None])[None] & earlier[None] & writes[:, :, None], axis=1)  # [T, 2T]
        at = jnp.where(writes & ~lose, target[None], flat.shape[0])  # out of range: dropped
        out = jnp.broadcast_to(flat, (T,) + flat.shape).at[t, at].set(
            jnp.broadcast_to(vals.astype(flat.dtype), at.shape), mode="drop")
        return out.reshape((T,) + grid.shape)

    blocks = scatter(state.blocks, (cells[:, 0] * Y + cells[:, 1]) * Z + cells[:, 2], ids)
    heightmap = scatter(state.heightmap, cells[:, 0] * Z + cells[:, 2], hm)
    return blocks, heightmap


def render_clip(state: EnvState, poses: jax.Array, params: EnvParams, spec: ControllerSpec) -> jax.Array:
    """``[16, H, W, 3]`` uint8: the frames of one world's pose clip ``poses [16, F]`` (oldest first; the
    newest is ``state``'s), each rendered from its grid (:func:`clip_grids`), so the frames equal those
    rendered at their own steps."""
    bs, hs = clip_grids(state, poses)
    return jax.vmap(lambda b, h, r: render_lib.render(posed(state.replace(blocks=b, heightmap=h), r), params,
                                                      spec.sp, spec.render))(bs, hs, poses)


_row = plans.plan_row


def init_carry(keys: jax.Array, params: EnvParams, plans: jax.Array, plan_lens: jax.Array,
               spec: ControllerSpec, embed_dim: int) -> ControllerCarry:
    """Reset ``N`` worlds (``keys [N, 2]``, per-world ``params``) with plans ``[N, P, 3]``."""
    sp = spec.sp
    state, ts = jax.vmap(lambda k, p: env_lib.reset(k, p, sp))(keys, params)
    return carry_from_states(state, ts.observation, params, plans, plan_lens, spec, embed_dim)


def carry_from_states(state: EnvState, obs: Observation, params: EnvParams, plans, plan_lens,
                      spec: ControllerSpec, embed_dim: int) -> ControllerCarry:
    """A carry starting from given world states (e.g. saved failure contexts).
    The memory capacity K of ``spec.moec`` sizes the per-slot context sums."""
    n = plan_lens.shape[0]
    frames = jax.vmap(lambda s, o, p: _frame(s, o, p, spec))(state, obs, params)
    clip, clip_at = clip_lib.ring_init(frames)
    fp = spec.failure.params()
    rows = jax.vmap(_row)(plans, jnp.zeros((n,), jnp.int32), plan_lens)
    meas = jax.vmap(task_lib.subgoal_measure)(state, rows)
    tracker = jax.vmap(lambda r, m, s: failure.init_tracker(r, m, s, fp))(rows, meas, state.step)
    zeros_i = jnp.zeros((n,), jnp.int32)
    ts = jax.vmap(teacher_lib.init_teacher)(plans, plan_lens, state) if spec.policy == "teacher" else None
    return ControllerCarry(
        state=state, obs=obs, plan=jnp.asarray(plans, jnp.int32), plan_len=jnp.asarray(plan_lens, jnp.int32),
        ptr=jnp.full((n,), -1, jnp.int32),  # -1: the first step "starts" subgoal 0 and routes it
        macro=jax.vmap(lambda _: macro_lib.MacroState.init())(zeros_i), route=routing.empty_route_cache(n),
        pending=jnp.zeros((n,), bool), clip=clip, clip_at=clip_at, z=jnp.zeros((n, embed_dim), jnp.float32), tracker=tracker,
        done=jnp.zeros((n,), bool), success=jnp.zeros((n,), bool), steps=zeros_i,
        ret=jnp.zeros((n,), jnp.float32), failures=zeros_i, planning=zeros_i, control=zeros_i,
        fail_state=jax.tree.map(lambda x: jnp.zeros((spec.fail_capacity,) + x.shape[1:], x.dtype), state),
        fail_row=jnp.zeros((spec.fail_capacity, 3), jnp.int32),
        fail_z=jnp.zeros((spec.fail_capacity, embed_dim), jnp.float32),
        fail_world=jnp.full((spec.fail_capacity,), -1, jnp.int32), fail_n=jnp.int32(0), slot_z_sum=jnp.zeros((spec.moec.capacity, embed_dim), jnp.float32),
        slot_z_n=jnp.zeros((spec.moec.capacity,), jnp.int32), teacher=ts,
        **(dict(start_want=jnp.full((n, 3), -1, jnp.int32), start_state=jax.tree.map(jnp.zeros_like, state),
                start_z=jnp.zeros((n, embed_dim), jnp.float32), start_at=jnp.full((n,), -1, jnp.int32))
           if spec.record_starts else {}),
        **(dict(trail_state=jax.tree.map(lambda x: jnp.zeros((n, spec.trail_len) + x.shape[1:], x.dtype), state),
                trail_at=jnp.full((n, spec.trail_len), -1, jnp.int32), trail_n=zeros_i,
                seg_over=jnp.zeros((n,), bool), seg_ok=jnp.zeros((n,), bool), seg_end=jnp.full((n,), -1, jnp.int32))
           if spec.trail_len else {}))


def _encode_selected(carry: ControllerCarry, params: EnvParams, cp: ControllerParams, sel, spec: ControllerSpec):
    """``[m, D]`` context embeddings of the worlds ``sel`` (``n``: padding).  With routed clips the
    frames are rendered here, one world at a time and only for the real rows (a loop whose trip count is
    the number of worlds routed on this step, so a step that routes nobody renders nothing)."""
    n = carry.ptr.shape[0]
    rows = jnp.minimum(sel, n - 1)
    if not _routed_clips(spec):
        return enc_lib.encode(spec.encoder, cp.encoder, context_clip(carry, spec, rows), spec.enc_cfg)
    d = carry.z.shape[-1]

    def one(i, z):
        w = rows[i]
        at = lambda t: jax.tree.map(lambda x: x[w], t)  # noqa: E731
        frames = render_clip(at(carry.state), clip_lib.ring_clip(carry.clip[w], carry.clip_at[w]), at(params), spec)
        return z.at[i].set(enc_lib.encode(spec.encoder, cp.encoder, frames[None], spec.enc_cfg)[0].astype(z.dtype))

    return jax.lax.fori_loop(0, jnp.sum(sel < n), one, jnp.zeros((sel.shape[0], d), carry.z.dtype))


def _route(carry: ControllerCarry, memory: ExpertMemory, cp: ControllerParams, need, rows, spec: ControllerSpec,
           params: EnvParams):
    """``routing.route_decisions`` for the worlds that need a decision, encoding only the
    clips of the (at most ``max_routes``) worlds it will route this step."""
    n = need.shape[0]
    m = min(spec.max_routes, n // spec.copies)  # per copy
    sel = routing.decision_rows(need, m, spec.copies)  # the rows route_decisions picks
    z_sel = _encode_selected(carry, params, cp, sel, spec)
    z = carry.z.at[sel].set(z_sel, mode="drop")
    cache, pending, _ = routing.route_decisions(memory, carry.route, need, rows[:, 1], z, spec.moec, m,
                                                copies=spec.copies, live=carry.slot_mask)
    # Contexts in which each memory expert was chosen: summed per slot for z_bar (Eq. 23).
    chosen = need & ~pending & ~cache.used_base
    slot = jnp.where(chosen, jnp.clip(cache.index, 0, memory.capacity - 1), memory.capacity)
    z_sum = carry.slot_z_sum.at[slot].add(z, mode="drop")
    z_n = carry.slot_z_n.at[slot].add(1, mode="drop")
    return cache, z, pending, z_sum, z_n


def step(key, carry: ControllerCarry, params: EnvParams, cp: ControllerParams, memory: ExpertMemory,
         spec: ControllerSpec, judge=None):
    """One step of all worlds: (carry, trace). ``judge``: a ``moec_jax.control.judge.JudgeCallback`` or None.

    trace: expert ``[N]`` i32 (memory slot, ``BASE`` or ``MACRO``), ptr ``[N]`` i32 after the step (-1:
    the judge replanned), ptr_acted ``[N]`` i32 the subgoal the step acted on (before any replan), reward
    ``[N]`` f32, failed ``[N]`` bool, psi ``[N]`` i32 (-1 where not judged), live ``[N]`` bool,
    row ``[N, 3]`` i32 the subgoal, entropy ``[N]`` f32 the acting head's policy entropy (nats),
    day ``[N]`` bool, height ``[N]`` i32 the feet's cell above the floor, health ``[N]`` the agent's (of 20),
    all at the state acted in; hurt ``[N, 3]`` f32 the damage the step dealt, by source
    (``envs.env.DAMAGE_SOURCES``: fall, lava, mob).
    """
    sp, n = spec.sp, carry.ptr.shape[0]
    if n % spec.copies:
        raise ValueError(f"{n} worlds cannot be split into copies={spec.copies}")
    k_act, k_env, k_teach = jax.random.split(key, 3)
    state, obs = carry.state, carry.obs
    ptr = _advance_batch(carry, state)
    acted = ptr  # the subgoal this step acts on (the judge may set ptr to -1 below: replanned)
    rows = jax.vmap(_row)(carry.plan, ptr, carry.plan_len)
    motor = jax.vmap(macro_lib.is_motor)(rows)
    started = (ptr != carry.ptr) & motor
    # Context clip (App. A.2) and routing at subgoal start (Sec. 3.2).
    frames = jax.vmap(lambda s, o, p: _frame(s, o, p, spec))(state, obs, params)
    clip, clip_at = clip_lib.ring_push(carry.clip, carry.clip_at, frames)
    carry = carry.replace(clip=clip, clip_at=clip_at)
    # A world still waiting from an earlier step is routed now (unless its subgoal ended).  A world whose
    # episode has ended is not routed: it would take a routing decision from a live world and add its
    # context to the slot's z_bar sums.
    need = (started | (carry.pending & motor)) & ~carry.done
    cache, z, pending, z_sum, z_n = _route(carry, memory, cp, need, rows, spec, params)
    starts = {}
    if carry.start_want is not None:  # the subgoal-start snapshot: this (pre-step) state, where z was taken
        hit = need & ~pending & (carry.start_at < 0) & jnp.all(rows == carry.start_want, axis=-1)
        starts = dict(start_state=jax.lax.cond(hit.any(), lambda: jax.tree.map(
                          lambda a, b: jnp.where(_bcast(hit, a), a, b), state, carry.start_state),
                          lambda: carry.start_state),
                      start_z=jnp.where(hit[:, None], z, carry.start_z),
                      start_at=jnp.where(hit, state.step, carry.start_at))
    if carry.trail_state is not None:  # the segment after that start: a ring of states until it ends
        K = spec.trail_len
        on_row = jnp.all(rows == carry.start_want, axis=-1)
        open_ = (carry.start_at >= 0) & ~carry.seg_over  # started on an earlier step, not ended yet
        # the row is no longer acted on at this state: done (or replanned away); an ended episode's world, which
        # the full batch steps on, closes nothing
        left = open_ & ~on_row & ~carry.done
        left_ok = left & jax.vmap(task_lib.subgoal_done)(state, carry.start_want)
        write = open_ & on_row & ~carry.done & (state.step % spec.trail_stride == 0)
        slot = jnp.where(write, carry.trail_n % K, K)  # K: not written (dropped)
        at_rows = jnp.arange(n)
        starts.update(
            trail_state=jax.lax.cond(write.any(), lambda: jax.tree.map(
                lambda b, x: b.at[at_rows, slot].set(x, mode="drop"), carry.trail_state, state),
                lambda: carry.trail_state),
            trail_at=carry.trail_at.at[at_rows, slot].set(state.step, mode="drop"),
            trail_n=carry.trail_n + write.astype(jnp.int32))
    # Action from the routed head (Eq. 11) on the frozen backbone.
    expert = jnp.where(cache.used_base, -1, jnp.clip(cache.index, 0, memory.capacity - 1))
    logits, _ = spec.net.apply_routed(cp.backbone, memory.heads, cp.base_head, expert, obs, rows, spec.head_tile)
    sampled = (sampling.first_argmax(logits, -1) if spec.greedy
               else sample_actions(k_act, logits, spec.copies, carry.world, spec.worlds))
    teacher_state = carry.teacher
    if spec.policy == "teacher":
        synced = carry.teacher.replace(ptr=ptr, plan=carry.plan, plan_len=carry.plan_len)  # after replanning
        t_act, teacher_state = teacher_lib.teacher_step_batch(k_teach, synced, state, sp)
        sampled = t_act
    # Macro executor for craft / smelt / place / equip (and station pick-up).
    m_act, m_state, m_status = jax.vmap(lambda s, r, ms: macro_lib.macro_step(s, r, ms, sp))(state, rows, carry.macro)
    use_macro = ~motor | jax.vmap(macro_lib.busy)(carry.macro)
    action = jnp.where(use_macro, m_act, sampled).astype(jnp.int32)
    macro_state = jax.tree.map(lambda a, b: jnp.where(_bcast(use_macro, a), a, b), m_state, carry.macro)
    new_state, ts, hurt = jax.vmap(lambda k, s, a, p: env_lib.step_with_damage(k, s, a, p, sp))(
        world_keys(k_env, n, spec.copies, carry.world, spec.worlds), state, action, params)
    # Episode outcome: the one definition of success / done shared with every evaluation loop.
    done, success, steps, live = track_outcome(carry.done, carry.success, carry.steps, ts)
    # Failure detection (App. A.3) and the judge (Sec. 3.3), only on failure steps.
    fp = spec.failure.params()
    infeasible = use_macro & (m_status == macro_lib.INFEASIBLE)
    tr, failed, reason, _ = jax.vmap(lambda t, s, r, a, i: failure.observe(t, s, r, fp, a, i))(
        carry.tracker, new_state, rows, live & (ptr < carry.plan_len), infeasible)
    psi = jnp.full((n,), -1, jnp.int32)
    plan, plan_len = carry.plan, carry.plan_len
    if judge is not None:
        ctx = jax.vmap(lambda s, t, r, rs, p: failure.make_context(s, t, r, rs, sp, p))(
            new_state, carry.tracker, rows, reason, ptr)
        out = judge(failed, ctx, states=new_state, plan=plan, plan_len=plan_len,
                    goal=(params.target_tag, params.target_count, params.require_equip),
                    memory_size=live_slots(memory, carry.slot_mask))
        psi = out.psi
        if out.plan is not None:
            plan, plan_len = out.plan, out.plan_len
            ptr = jnp.where(out.replanned, -1, ptr)  # re-start at the new plan's first subgoal
    control = failed & (psi != 0)
    # Every control failure is kept (ring buffer of C snapshots, in world order within a step).
    C = spec.fail_capacity
    pos = jnp.where(control, (carry.fail_n + jnp.cumsum(control) - 1) % C, C)  # C: not written (dropped)
    snap = (new_state, rows, z, jnp.arange(n, dtype=jnp.int32) if carry.world is None else carry.world)
    buf = (carry.fail_state, carry.fail_row, carry.fail_z, carry.fail_world)
    fail_state, fail_row, fail_z, fail_world = jax.lax.cond(
        control.any(), lambda: jax.tree.map(lambda b, x: b.at[pos].set(x, mode="drop"), buf, snap), lambda: buf)
    if carry.trail_state is not None:  # a failure on the row or the episode's end closes the segment
        acting = (open_ | hit) & on_row  # the start step itself included
        fail_seg = acting & failed & live
        end_done = acting & done & ~carry.done
        # the episode ended on the step that completed the subgoal (e.g. it was the task's last), alive
        ok_done = (end_done & ~fail_seg & jax.vmap(task_lib.subgoal_done)(new_state, carry.start_want)
                   & (new_state.health > 0))
        ended = left | fail_seg | end_done
        starts.update(seg_over=carry.seg_over | ended, seg_ok=carry.seg_ok | left_ok | ok_done,
                      seg_end=jnp.where(left, state.step, jnp.where(ended, new_state.step, carry.seg_end)))
    code = jnp.where(use_macro, MACRO, jnp.where(cache.used_base, BASE, cache.index))
    new = carry.replace(
        state=new_state, obs=ts.observation, plan=plan, plan_len=plan_len, ptr=ptr, macro=macro_state,
        route=cache, pending=pending, z=z, tracker=tr, done=done, success=success, steps=steps,
        ret=carry.ret + jnp.where(live, ts.reward, 0.0), failures=carry.failures + (failed & live),
        planning=carry.planning + (failed & live & (psi == 0)), control=carry.control + (control & live),
        fail_state=fail_state, fail_row=fail_row, fail_z=fail_z, fail_world=fail_world,
        fail_n=carry.fail_n + jnp.sum(control).astype(jnp.int32),
        slot_z_sum=z_sum, slot_z_n=z_n, teacher=teacher_state, **starts)
    # What the card and the per-context reports read: the subgoal row, the routed head's entropy
    # (nats), light and the feet's height at the state the action was chosen in.
    entropy = dagger.masked_entropy(logits)
    trace = {"expert": code, "ptr": ptr, "ptr_acted": acted, "reward": ts.reward, "failed": failed, "psi": psi, "live": live,
             "row": rows, "entropy": entropy, "day": obs.agent[:, _IS_DAY] > 0.5, "height": state.pos[:, 1] - sp.pad_y,
             "health": state.health, "hurt": hurt}
    return new, trace


def _noise_rows(n: int, copies: int, world, worlds: int):
    """(rows drawn, ``[n]`` row of each world in the draw) for a batch of ``n`` rows: the draw covers
    ``worlds / copies`` worlds (``worlds = 0``: ``n``), world ids ``world`` (None: ``arange(n)``); copies of a
    world share its row (``ControllerSpec.copies``)."""
    total = worlds or n
    base = total // copies
    ids = jnp.arange(n, dtype=jnp.int32) if world is None else world
    return base, ids % base


def sample_actions(key, logits: jax.Array, copies: int = 1, world=None, worlds: int = 0) -> jax.Array:
    """``[N]`` i32 actions drawn from ``logits [N, A]``, Gumbel-max as ``jax.random.categorical``.

    The noise is that of the episode's whole batch, each row taking its world's row: with ``copies > 1``
    the ``N / copies`` rows of noise are shared by every copy (``ControllerSpec.copies``), and for a
    compacted batch (``world [N]`` i32 ids among ``worlds`` worlds, ``ControllerSpec.worlds``) each row
    takes its world's row of the whole batch's draw.  Either way a row's action is the one a separate run of
    its world would draw (bitwise, given its logits)."""
    n = logits.shape[0]
    if copies == 1 and world is None and worlds in (0, n):
        return sampling.categorical(key, logits)
    base, rows = _noise_rows(n, copies, world, worlds)
    noise = jax.random.gumbel(key, (base,) + logits.shape[1:], logits.dtype)
    return sampling.first_argmax(noise[rows] + logits, -1)


def world_keys(key, n: int, copies: int = 1, world=None, worlds: int = 0) -> jax.Array:
    """``[n, 2]`` per-world keys: ``split(key, n)``; with ``copies > 1`` those of ``n / copies`` worlds,
    repeated for every copy; for a compacted batch (``world``, ``worlds``: ``sample_actions``) each row's
    world's key of the whole batch's split."""
    if copies == 1 and world is None and worlds in (0, n):
        return jax.random.split(key, n)
    base, rows = _noise_rows(n, copies, world, worlds)
    return jax.random.split(key, base)[rows]


def live_slots(memory: ExpertMemory, slot_mask=None):
    """The number of memory experts a world can be routed to: i32 scalar, or ``[N]`` under a per-world
    ``slot_mask [N, K]`` (what the judge records as the memory size of a verdict)."""
    if slot_mask is None:
        return memory.valid.sum()
    return (memory.valid[None] & slot_mask).sum(-1)


def _advance_batch(carry: ControllerCarry, state: EnvState) -> jax.Array:
    """Plan pointers after skipping subgoals that hold.  A pointer of -1 (a fresh or
    replanned world) becomes its first undone subgoal, which counts as a subgoal start."""
    return jax.vmap(plans.advance_pointer)(carry.plan, jnp.maximum(carry.ptr, 0), carry.plan_len, state)


def _bcast(mask, x):
    return mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))


def run(key, carry: ControllerCarry, params: EnvParams, cp: ControllerParams, memory: ExpertMemory,
        spec: ControllerSpec, steps: int, judge=None):
    """``steps`` (static) controller steps in one ``lax.scan``: (carry, trace ``[steps, N]``)."""

    def body(c, k):
        return step(k, c, params, cp, memory, spec, judge)

    return jax.lax.scan(body, carry, jax.random.split(key, steps))


def expert_usage(trace: dict, capacity: int) -> np.ndarray:
    """``[N, capacity + 2]`` i32 steps each world spent on each expert slot, then base, then macro."""
    e = np.asarray(trace["expert"])
    live = np.asarray(trace["live"])
    out = np.zeros((e.shape[1], capacity + 2), np.int64)
    for w in range(e.shape[1]):
        v = e[live[:, w], w]
        v = np.where(v == BASE, capacity, np.where(v == MACRO, capacity + 1, v))
        out[w] = np.bincount(v, minlength=capacity + 2)
    return out
