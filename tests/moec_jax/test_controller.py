"""Controller scan: teacher-as-policy solves short tasks, the judge runs only on failure steps,
routing serves a memory expert, the base head is the fallback."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import tasks
from moec_jax.control import controller as C
from moec_jax.nets import encoder as enc_lib
from moec_jax.control import failure, judge as judge_lib
from moec_jax.core import memory as mem_lib
from moec_jax.scripted import planner
from moec_jax.core.config import MoECConfig
from moec_jax.nets.networks import Policy

N, STEPS, K, D = 4, 200, 4, 512


def _setup(sp, policy, names, biomes, fail_cfg=None, plans=None):
    net = Policy(sp=sp)
    p = net.init(jax.random.PRNGKey(0))
    spec = C.ControllerSpec(sp=sp, net=net, encoder="symbolic", policy=policy, max_routes=2,
                            failure=fail_cfg or failure.FailureConfig(), moec=MoECConfig(capacity=K))
    enc = enc_lib.init_symbolic(jax.random.PRNGKey(1), D)
    cp = C.ControllerParams(backbone=p["backbone"], base_head=p["head"], encoder=enc)
    mem = mem_lib.create_memory(K, p["head"], D, 20)
    params = tasks.stack_params([tasks.task_params(n, biome=b).replace(hostile_spawn_rate=jnp.float32(0.0))
                                 for n, b in zip(names, biomes)])
    plans = plans or [planner.plan_task(n) for n in names]
    rows = jnp.asarray(np.stack([planner.plan_array(pl)[0] for pl in plans]))
    lens = jnp.asarray([len(pl) for pl in plans], jnp.int32)
    carry = C.init_carry(jax.random.split(jax.random.PRNGKey(2), N), params, rows, lens, spec, D)
    return spec, cp, mem, params, carry


def test_teacher_policy_solves_short_tasks_judge_on_failures_only_and_replanning_recovers(sp):
    names = ["dirt", "wheat_seeds", "flower", "stick"]
    biomes = ["plains", "plains", "flower_forest", "forest"]
    plans = [planner.plan_task(n) for n in names]
    # An injected planning error: the stick plan drops "craft planks" (a missing prerequisite).
    broken = [g for g in plans[3] if g.target != "planks"]
    assert planner.replay(broken, tasks.inventory_vector({}))[2] is not None
    plans[3] = broken
    # A short no-progress window so that some subgoals fail on the way (the judge is exercised).
    spec, cp, mem, params, carry = _setup(sp, "teacher", names, biomes, failure.FailureConfig.uniform(40, 15), plans)
    cb = judge_lib.JudgeCallback(judge_lib.make_judge("rule"), sp, replan=judge_lib.default_replanner)
    run = jax.jit(lambda k, c: C.run(k, c, params, cp, mem, spec, STEPS, judge=cb))
    out, trace = run(jax.random.PRNGKey(3), carry)
    assert np.asarray(out.success).all(), dict(zip(names, np.asarray(out.success)))
    failed_steps = int(np.asarray(trace["failed"]).any(1).sum())
    assert failed_steps > 0 and cb.calls == failed_steps
    judged = np.asarray(trace["psi"]) >= 0
    assert (judged == np.asarray(trace["failed"])).all()
    # The broken plan was judged a planning error (psi = 0) and replanned.
    psi_stick = np.asarray(trace["psi"])[:, 3]
    assert (psi_stick == 0).any() and int(out.planning[3]) >= 1


def test_heads_policy_routes_a_matching_expert_and_falls_back_to_base(sp):
    names = ["dirt", "dirt", "wheat_seeds", "wheat_seeds"]
    spec, cp, mem, params, carry = _setup(sp, "heads", names, ["plains"] * 4)
    # One expert for "mine dirt", keyed by world 0's starting context: worlds on dirt route to it.
    z0 = enc_lib.encode("symbolic", cp.encoder, C.context_clip(carry, spec)[0])
    mem = mem_lib.insert(mem, jnp.int32(tasks.SUBGOALS["dirt"][1]), z0, cp.base_head, jnp.int32(0))[0]
    run = jax.jit(lambda k, c, m: C.run(k, c, params, cp, m, spec, 30))
    out, trace = run(jax.random.PRNGKey(3), carry, mem)
    first = np.asarray(trace["expert"])[0]
    assert first[0] == 0  # routed to slot 0 (same context, same subgoal)
    assert (first[2:] == C.BASE).all()  # seeds: no candidate expert -> base head
    usage = C.expert_usage(trace, K)
    assert usage.shape == (N, K + 2) and usage.sum() == int(np.asarray(trace["live"]).sum())
    assert np.isfinite(np.asarray(out.z)).all()


def test_context_clip_is_the_last_16_observations_features(sp):
    """The controller's ring of symbolic frames, read by ``context_clip``, is the shifted clip of the features
    of the observations each step acted on (the padding of the first one included) after every step."""
    from moec_jax.nets import clips as clip_lib, features

    names = ["dirt", "wheat_seeds", "dirt", "oak_log"]
    spec, cp, mem, params, carry = _setup(sp, "heads", names, ["plains", "plains", "plains", "forest"])
    feat = jax.vmap(features.symbolic_features)
    ref = jax.vmap(lambda f: clip_lib.clip_init(f, 1))(feat(carry.obs))
    step = jax.jit(lambda k, c: C.step(k, c, params, cp, mem, spec)[0])
    for t in range(20):
        ref = jax.vmap(lambda c, f: clip_lib.clip_push(c, f, 1))(ref, feat(carry.obs))
        carry = step(jax.random.PRNGKey(t), carry)
        if t in (0, 6, 15, 16, 19):
            np.testing.assert_array_equal(np.asarray(C.context_clip(carry, spec)), np.asarray(ref), err_msg=f"step {t}")
    np.testing.assert_array_equal(np.asarray(C.context_clip(carry, spec, jnp.array([3, 1]))), np.asarray(ref[jnp.array([3, 1])]))
    assert int(np.asarray(carry.clip_at)[0]) == 20 % 16


def test_routed_clips_render_the_frames_of_their_own_steps(sp, params, jit_reset):
    """clip_render="routed": 16 pose rows (with the undo records of the cells a step can change) and the
    newest state give back, frame by frame, the frames rendered at their own steps, while the agent
    mines, places, moves and turns."""
    from envs import actions as A, content, env as env_lib, render as render_lib
    from tests.conftest import flat_state, give

    state = flat_state(jit_reset(jax.random.PRNGKey(4), params)[0], sp).replace(pitch=jnp.int32(2))
    state = give(state, dirt=8, wooden_pickaxe=1)
    place = A.PLACE_START + content.PLACEABLE.index("dirt")
    acts = np.random.default_rng(0).choice(
        [A.ATTACK] * 6 + [place] * 3 + [A.FORWARD, A.TURN_LEFT, A.LOOK_UP, A.LOOK_DOWN, A.JUMP], size=40)
    spec = C.ControllerSpec(sp=sp, net=Policy(sp=sp), encoder="clip", clip_render="routed")

    def body(s, xs):
        k, a = xs
        out = (C.pose_row(s), render_lib.render(s, params, sp, spec.render), s)
        return env_lib.step(k, s, a, params, sp)[0], out

    run = jax.jit(lambda s: jax.lax.scan(body, s, (jax.random.split(jax.random.PRNGKey(5), len(acts)),
                                                   jnp.asarray(acts, jnp.int32))))
    _, (poses, frames, states) = run(state)
    assert int((np.asarray(states.blocks[0]) != np.asarray(states.blocks[-1])).sum()) >= 3  # the world changed
    clip = jax.jit(lambda s, p: C.render_clip(s, p, params, spec))
    for end in (16, 28, 40):
        last = jax.tree.map(lambda x: x[end - 1], states)
        got = clip(last, poses[end - 16:end])
        np.testing.assert_array_equal(np.asarray(got), np.asarray(frames[end - 16:end]))
    with pytest.raises(ValueError, match="clip_render"):
        C.ControllerSpec(clip_render="sometimes")


def _clip_grids_scan(state, poses):
    """What ``render_clip`` did before ``clip_grids`` (kept verbatim as the reference): a reverse scan that emits
    frame t's grid, then writes step t-1's undo record back (the attack cell last)."""
    def undo(blocks, heightmap, row, keep=True):
        u = row[-10:]
        cells, ids, hm = u[:8].reshape(2, 4)[:, :3], u[:8].reshape(2, 4)[:, 3], u[8:]
        for i in (1, 0):
            c = cells[i]
            blocks = blocks.at[c[0], c[1], c[2]].set(jnp.where(keep, ids[i].astype(blocks.dtype), blocks[c[0], c[1], c[2]]))
            heightmap = heightmap.at[c[0], c[2]].set(jnp.where(keep, hm[i].astype(heightmap.dtype), heightmap[c[0], c[2]]))
        return blocks, heightmap

    def back(bh, x):
        row, keep = x
        return undo(*bh, row, keep), bh

    T = poses.shape[0]
    prev = (jnp.concatenate([poses[:1], poses[:-1]]), jnp.arange(T) > 0)
    return jax.lax.scan(back, (state.blocks, state.heightmap), prev, reverse=True)[1]


def test_clip_grids_equal_the_undo_scan_they_replaced(sp, params, jit_reset):
    """``clip_grids`` (one scatter of each frame's winning undo writes) equals the reverse scan of undo records
    on pose clips whose records name the same cells many times: the attack and place cell of one row equal,
    one cell undone by several rows, one column with several cells (the heightmap), and random cells."""
    state = jit_reset(jax.random.PRNGKey(4), params)[0]
    X, Y, Z = state.blocks.shape
    rng = np.random.default_rng(0)
    row_len = C.pose_row(state).shape[0]
    clips = []
    for trial in range(6):
        poses = np.zeros((16, row_len), np.int32)
        pool = rng.integers([0, 0, 0], [X, Y, Z], size=(3, 3))  # a few cells, drawn from often
        pool[1, [0, 2]] = pool[0, [0, 2]]  # two cells of one column
        for t in range(16):
            for i in range(2):
                c = pool[rng.integers(3)] if rng.random() < 0.7 else rng.integers([0, 0, 0], [X, Y, Z])
                if i == 1 and rng.random() < 0.3:
                    c = poses[t, -10:-7]  # the place cell equals the attack cell
                poses[t, -10 + 4 * i:-7 + 4 * i] = c
                poses[t, -7 + 4 * i] = rng.integers(0, 41)
                poses[t, -2 + i] = rng.integers(0, Y)
        clips.append(poses)
    new = jax.jit(C.clip_grids)
    ref = jax.jit(_clip_grids_scan)
    for poses in clips:
        for got, want in zip(new(state, jnp.asarray(poses)), ref(state, jnp.asarray(poses))):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert (np.asarray(new(state, jnp.asarray(clips[0]))[0][0]) != np.asarray(state.blocks)).any()  # frame 0 differs


@pytest.mark.slow  # two compiles of the whole controller with the clip encoder: about 150 s alone, 300 s loaded
def test_routed_clips_route_like_every_step_clips_in_the_controller(sp):
    """The whole controller with the clip encoder: routed clips (rendered at routing only) give the same
    context embeddings, routing decisions and actions as clips rendered every step, same keys."""
    import dataclasses

    from envs import render as render_lib

    names = ["dirt", "dirt", "wheat_seeds", "oak_log"]
    spec, cp, mem, params, _ = _setup(sp, "heads", names, ["plains", "plains", "plains", "forest"])
    ecfg = enc_lib.EncoderConfig(embed_dim=D, frame_height=16, frame_width=16, width=32, heads=2, text_width=32)
    rp = render_lib.RenderParams(width=16, height=16)
    cp = cp.replace(encoder=enc_lib.init_clip_model(jax.random.PRNGKey(9), ecfg))
    every = dataclasses.replace(spec, encoder="clip", enc_cfg=ecfg, render=rp, clip_render="every_step")
    routed = dataclasses.replace(every, clip_render="routed")
    plans = [planner.plan_task(n) for n in names]
    rows = jnp.asarray(np.stack([planner.plan_array(pl)[0] for pl in plans]))
    lens = jnp.asarray([len(pl) for pl in plans], jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(2), N)
    c_every = C.init_carry(keys, params, rows, lens, every, D)
    # A memory expert keyed by world 0's first context, so that routing has a real choice to make.
    z0 = enc_lib.encode("clip", cp.encoder, C.context_clip(c_every, every, jnp.arange(1)), ecfg)[0]
    mem = mem_lib.insert(mem, jnp.int32(tasks.SUBGOALS["dirt"][1]), z0, cp.base_head, jnp.int32(0))[0]
    out = {}
    for name, s in (("every", every), ("routed", routed)):
        carry = C.init_carry(keys, params, rows, lens, s, D)
        out[name] = jax.jit(lambda k, c, s=s: C.run(k, c, params, cp, mem, s, 40))(jax.random.PRNGKey(3), carry)
    (ce, te), (cr, tr) = out["every"], out["routed"]
    assert cr.clip.shape == (N, 16, C.pose_row(jax.tree.map(lambda x: x[0], cr.state)).shape[0])  # poses, not frames
    np.testing.assert_allclose(np.asarray(cr.z), np.asarray(ce.z), atol=1e-5)
    for k in ("expert", "ptr", "failed", "live"):
        np.testing.assert_array_equal(np.asarray(tr[k]), np.asarray(te[k]), err_msg=k)
    assert (np.asarray(te["expert"]) == 0).any()  # the memory expert was routed to
    np.testing.assert_array_equal(np.asarray(cr.state.pos), np.asarray(ce.state.pos))


def test_copies_share_action_noise_and_env_keys():
    """``ControllerSpec.copies``: copy v of a world draws the action and env keys a run of the
    world alone draws (bitwise), so copies differ only where their logits differ."""
    key = jax.random.PRNGKey(3)
    logits = jax.random.normal(jax.random.PRNGKey(4), (5, 7))
    tiled = jnp.concatenate([logits, logits + 0.0, logits.at[2].add(3.0)])
    a1 = np.asarray(C.sample_actions(key, logits))
    a3 = np.asarray(C.sample_actions(key, tiled, copies=3))
    np.testing.assert_array_equal(a3[:5], a1)
    np.testing.assert_array_equal(a3[5:10], a1)
    np.testing.assert_array_equal(a3[10:], np.asarray(C.sample_actions(key, tiled[10:])))
    np.testing.assert_array_equal(np.asarray(C.world_keys(key, 15, copies=3)),
                                  np.tile(np.asarray(jax.random.split(key, 5)), (3, 1)))
    with pytest.raises(ValueError, match="copies"):
        C.ControllerSpec(copies=2, policy="teacher")
