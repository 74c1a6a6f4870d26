"""Clip buffer (App. A.2 padding), context encoders (unit norm, determinism, orbax
round trip), captions, and same-context clips embedding closer than different ones."""
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import actions as A, render, tasks
from moec_jax.nets import clips as clip_lib, context_data as cd, encoder as enc
from moec_jax.infra.checkpoint import CheckpointError
from moec_jax.nets import pretrained

CKPT = Path(pretrained.DEFAULT_ENCODER)
CFG = enc.EncoderConfig()
RP = render.RenderParams(width=CFG.frame_width, height=CFG.frame_height)
SMALL = enc.EncoderConfig(embed_dim=64, frame_height=16, frame_width=16, width=32, heads=2, text_width=32)


def _init(key, cfg):
    return jax.jit(lambda k: {"clip": enc.init_clip_model(k, cfg), "symbolic": enc.init_symbolic(k, cfg.embed_dim)})(key)


# --------------------------------------------------------------------------- clip buffer
def test_clip_init_repeats_earliest_frame():
    f = jnp.arange(4 * 5 * 3, dtype=jnp.uint8).reshape(4, 5, 3)
    c = clip_lib.clip_init(f)
    assert c.shape == (clip_lib.CLIP_LEN, 4, 5, 3) and c.dtype == jnp.uint8
    assert all(np.array_equal(c[i], f) for i in range(clip_lib.CLIP_LEN))


def test_clip_push_keeps_order_and_padding():
    frames = [jnp.full((2, 2, 3), i, jnp.uint8) for i in range(20)]
    c = clip_lib.clip_init(frames[0])
    for i in range(1, 4):
        c = clip_lib.clip_push(c, frames[i])
    # After 3 pushes: the first frame padded 13 times, then frames 1..3 (newest last).
    assert [int(c[i, 0, 0, 0]) for i in range(16)] == [0] * 13 + [1, 2, 3]
    for i in range(4, 20):
        c = clip_lib.clip_push(c, frames[i])
    assert [int(c[i, 0, 0, 0]) for i in range(16)] == list(range(4, 20))


def test_clip_push_reset_repads_only_reset_worlds():
    b = 3
    clip = jnp.stack([clip_lib.clip_init(jnp.full((2, 2, 3), 10 + w, jnp.uint8)) for w in range(b)])
    frame = jnp.stack([jnp.full((2, 2, 3), 50 + w, jnp.uint8) for w in range(b)])
    out = jax.jit(clip_lib.clip_push_reset)(clip, frame, jnp.array([False, True, False]))
    assert out.shape == clip.shape
    assert np.array_equal(out[1], clip_lib.clip_init(frame[1]))  # new episode: its first frame x 16
    for w in (0, 2):
        assert np.array_equal(out[w, :15], clip[w, 1:]) and np.array_equal(out[w, 15], frame[w])


def test_clip_buffer_symbolic_rows_and_errors():
    row = jnp.arange(5, dtype=jnp.float32)
    c = clip_lib.clip_init(row, frame_ndim=1)
    assert c.shape == (16, 5)
    c = clip_lib.clip_push(c, row + 1, frame_ndim=1)
    assert float(c[-1, 0]) == 1.0 and float(c[-2, 0]) == 0.0
    with pytest.raises(ValueError, match="clip"):
        clip_lib.clip_push(jnp.zeros((8, 2, 2, 3)), jnp.zeros((2, 2, 3)))
    with pytest.raises(ValueError, match="reset"):
        clip_lib.clip_push_reset(jnp.zeros((2, 16, 2, 2, 3)), jnp.zeros((2, 2, 2, 3)), jnp.zeros((3,), bool))


def test_ring_clip_equals_the_shifted_clip():
    """The controller's ring (one frame written per world and step, pytree frames) read back oldest first
    equals the shifted clip (``clip_push``) after every push, padding included, for worlds whose ring slots
    differ."""
    b = 3
    frame = lambda i: (jnp.arange(b * 4, dtype=jnp.uint8).reshape(b, 4) + 10 * i,  # noqa: E731
                       {"f": jnp.full((b, 2), float(i)) + jnp.arange(b)[:, None]})
    ring, at = clip_lib.ring_init(frame(0))
    at = at.at[1].set(5)  # a world whose ring slots are rotated (all its slots hold the same first frame)
    ref = jax.tree.map(lambda f: jax.vmap(lambda x: clip_lib.clip_init(x, x.ndim))(f), frame(0))
    push = jax.jit(clip_lib.ring_push)
    for i in range(1, 21):
        ring, at = push(ring, at, frame(i))
        ref = jax.tree.map(lambda c, f: jax.vmap(lambda cc, ff: clip_lib.clip_push(cc, ff, ff.ndim))(c, f), ref, frame(i))
        got = clip_lib.ring_clip(ring, at)
        for g, r in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(r), err_msg=f"push {i}")
    assert [int(x) for x in at] == [20 % 16, (5 + 20) % 16, 20 % 16]
    one = clip_lib.ring_clip(jax.tree.map(lambda r: r[2], ring), at[2])  # one world, no batch axis
    np.testing.assert_array_equal(np.asarray(one[0]), np.asarray(ref[0][2]))


def test_symbolic_frame_features_match_numpy(jit_reset, jit_step, params, sp):
    """``frame_features(symbolic_frame(obs))`` (what the controller computes at routing from its clip) equals
    a NumPy reference of the symbolic features: sqrt block fractions, mob kinds present, six agent features."""
    from envs.types import AGENT_FEATURES
    from moec_jax.nets import features as F
    s, ts = jit_reset(jax.random.PRNGKey(3), params)
    obs = [ts.observation]
    for i, a in enumerate([A.FORWARD, A.TURN_LEFT, A.ATTACK, A.FORWARD, A.JUMP]):
        s, ts = jit_step(jax.random.PRNGKey(i), s, jnp.int32(a), params)
        obs.append(ts.observation)
    obs[-1] = obs[-1].replace(mob_kind=obs[-1].mob_kind.at[:3].set(jnp.array([2, 2, 5], obs[-1].mob_kind.dtype)))
    got = jax.jit(jax.vmap(lambda o: F.frame_features(F.symbolic_frame(o))))(jax.tree.map(lambda *x: jnp.stack(x), *obs))
    for o, g in zip(obs, np.asarray(got)):
        blocks = np.asarray(o.blocks).reshape(-1)
        hist = np.bincount(blocks, minlength=cd.content.NUM_BLOCKS).astype(np.float32) / blocks.size
        mobs = np.zeros(cd.content.NUM_MOB_TYPES, np.float32)
        mobs[np.asarray(o.mob_kind)] = 1.0
        mobs[0] = 0.0
        idx = [AGENT_FEATURES.index(n) for n in ("height", "depth_below_surface", "light", "is_day", "in_water", "in_lava")]
        want = np.concatenate([np.sqrt(hist), mobs, np.asarray(o.agent)[idx]])
        np.testing.assert_allclose(g, want, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(got[-1, cd.content.NUM_BLOCKS:cd.content.NUM_BLOCKS + 7])[[2, 5]], [1.0, 1.0])
    np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(jax.jit(F.symbolic_features)(obs[0])))


# --------------------------------------------------------------------------- encoders
@pytest.fixture(scope="session")
def enc_params():
    """The shipped checkpoint if present, else a fresh init (and whether it is trained)."""
    if (CKPT / "card.json").exists():
        params, cfg, _ = pretrained.load_encoder(CKPT)
        return params, cfg, True
    return _init(jax.random.PRNGKey(0), CFG), CFG, False


@pytest.fixture(scope="session")
def jit_encode(enc_params):
    _, cfg, _ = enc_params
    return {"clip": jax.jit(lambda p, x: enc.encode("clip", p, x, cfg)),
            "symbolic": jax.jit(lambda p, x: enc.encode("symbolic", p, x))}


def test_embeddings_unit_norm_and_deterministic(enc_params, jit_encode):
    params, cfg, _ = enc_params
    clips = jax.random.randint(jax.random.PRNGKey(1), (3, 16, cfg.frame_height, cfg.frame_width, 3), 0, 256).astype(jnp.uint8)
    feats = jax.random.uniform(jax.random.PRNGKey(2), (3, 16, cd.NUM_SYMBOLIC_FEATURES))
    for name, x in (("clip", clips), ("symbolic", feats)):
        z = jit_encode[name](params[name], x)
        assert z.shape == (3, enc.EMBED_DIM) and z.dtype == jnp.float32
        np.testing.assert_allclose(np.linalg.norm(np.asarray(z), axis=-1), 1.0, atol=1e-5)
        assert np.array_equal(np.asarray(z), np.asarray(jit_encode[name](params[name], x)))
    with pytest.raises(ValueError, match="unknown encoder"):
        enc.encode("mineclip", params["clip"], clips)


def test_encoder_orbax_round_trip(tmp_path):
    params = _init(jax.random.PRNGKey(3), SMALL)
    pretrained.save_encoder(tmp_path / "enc", params, SMALL, {"steps": 0})
    loaded, cfg, card = pretrained.load_encoder(tmp_path / "enc")
    assert cfg == SMALL and card["steps"] == 0
    same = jax.tree.map(lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b))), params, loaded)
    assert all(jax.tree.leaves(same))
    clips = jnp.zeros((1, 16, SMALL.frame_height, SMALL.frame_width, 3), jnp.uint8) + 90
    f = jax.jit(lambda p, x: enc.encode("clip", p, x, SMALL))
    np.testing.assert_array_equal(np.asarray(f(params["clip"], clips)), np.asarray(f(loaded["clip"], clips)))
    with pytest.raises(CheckpointError, match="pretrain_encoder"):
        pretrained.load_encoder(tmp_path / "missing")
    # One checkpoint format: the encoder's manifest says what it holds, so a backbone is refused.
    with pytest.raises(CheckpointError, match="not a context encoder"):
        pretrained.load_encoder(CKPT.parent / "backbone")


def test_clip_loss_finite_with_gradients():
    p = _init(jax.random.PRNGKey(5), SMALL)["clip"]
    clips = jax.random.randint(jax.random.PRNGKey(6), (4, 16, 16, 16, 3), 0, 256).astype(jnp.uint8)
    tokens = jnp.array([[1, 7, 0], [2, 8, 0], [1, 7, 0], [3, 9, 10]], jnp.int32)
    tokens = jnp.pad(tokens, ((0, 0), (0, cd.CAPTION_LEN - 3)))
    (loss, m), g = jax.jit(jax.value_and_grad(lambda q: enc.clip_loss(q, clips, tokens, SMALL), has_aux=True))(p)
    assert np.isfinite(float(loss)) and all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(g))
    assert 0.0 <= float(m["acc"]) <= 1.0


# --------------------------------------------------------------------------- contexts
def _carve_pocket(state, sp):
    """Move the agent into a 3x3x3 pocket carved 5 blocks below its feet (host-side edit)."""
    b = np.array(state.blocks)
    x, y, z = (int(v) for v in state.pos)
    y = max(sp.pad_y + 1, y - 6)
    b[x - 1:x + 2, y:y + 3, z - 1:z + 2] = cd.content.BLOCK["air"]
    return state.replace(blocks=jnp.asarray(b), pos=jnp.array([x, y, z], jnp.int32))


@pytest.fixture(scope="session")
def context_set(jit_reset, jit_step, sp):
    """Clips from 4 contexts x 3 worlds on the tiny world: frames, symbolic rows, labels."""
    rend = jax.jit(lambda s, p: render.render(s, p, sp, RP))
    feat = jax.jit(cd.symbolic_features)
    ctx_fn = jax.jit(lambda s, p: cd.context_of(s, p, sp))
    contexts = [("plains", "day", False), ("desert", "day", False), ("plains", "night", False), ("plains", "day", True)]
    frames, feats, labels = [], [], []
    for ci, (biome, light, under) in enumerate(contexts):
        p = tasks.task_params("wooden_pickaxe", biome=biome).replace(hostile_spawn_rate=jnp.float32(0.0))
        for w in range(3):
            s, ts = jit_reset(jax.random.PRNGKey(100 * ci + w), p)
            t = 0 if light == "day" else int(p.day_length) - 200
            s = s.replace(time=jnp.int32(t), yaw=jnp.int32(w % 4))
            if under:
                s = _carve_pocket(s, sp)
                s, ts = jit_step(jax.random.PRNGKey(w), s, jnp.int32(A.NOOP), p)
            clip = clip_lib.clip_init(rend(s, p))
            fclip = clip_lib.clip_init(feat(ts.observation), frame_ndim=1)
            for i, a in enumerate([A.TURN_RIGHT, A.FORWARD, A.TURN_LEFT, A.FORWARD]):
                s, ts = jit_step(jax.random.PRNGKey(1000 + i), s, jnp.int32(a), p)
                clip = clip_lib.clip_push(clip, rend(s, p))
                fclip = clip_lib.clip_push(fclip, feat(ts.observation), frame_ndim=1)
            frames.append(clip)
            feats.append(fclip)
            labels.append(ci)
        if under:
            assert int(ctx_fn(s, p)[1]) > 0 and int(ctx_fn(s, p)[2]) == 2  # underground and dark
    return jnp.stack(frames), jnp.stack(feats), np.array(labels)


def test_caption_tokens(jit_reset, params, sp):
    s, _ = jit_reset(jax.random.PRNGKey(0), params)
    s = s.replace(time=jnp.int32(0))
    toks = jax.jit(lambda s: cd.caption(s, params, sp, jnp.int32(cd.SUBGOALS.index("log"))))(s)
    assert toks.shape == (cd.CAPTION_LEN,) and toks.dtype == jnp.int32
    words = cd.decode(toks)
    assert words[0] == f"biome:{cd.BIOMES[int(s.biome)]}" and words[2] == "light:day" and words[3] == "subgoal:log"
    assert words[1] == "depth:surface"
    assert any(w.startswith("block:") for w in words) and len(set(cd.VOCAB)) == cd.VOCAB_SIZE


@pytest.mark.parametrize("name", ["symbolic", "clip"])
def test_same_context_closer_than_different(name, context_set, enc_params, jit_encode):
    params, _, trained = enc_params
    if name == "clip" and not trained:
        pytest.skip("no shipped encoder checkpoint (python -m experiments.build.pretrain_encoder)")
    frames, feats, labels = context_set
    p = params[name]
    if name == "symbolic" and not trained:
        p = enc.fit_symbolic(p, feats)
    z = np.asarray(jit_encode[name](p, frames if name == "clip" else feats))
    d = 1.0 - z @ z.T
    iu = np.triu_indices(len(z), 1)
    same = labels[iu[0]] == labels[iu[1]]
    assert d[iu][same].mean() < d[iu][~same].mean(), (d[iu][same].mean(), d[iu][~same].mean())
