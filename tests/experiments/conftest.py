"""Fixtures of the run tests: a tiny base controller and encoder saved like the shipped checkpoints."""
from __future__ import annotations

import jax
import pytest

from moec_jax.nets import encoder as enc_lib, pretrained
from moec_jax.nets.networks import Policy


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory, sp):
    """A freshly initialised tiny base controller and encoder, saved like the shipped ones."""
    d = tmp_path_factory.mktemp("ckpt")
    policy = Policy(sp=sp)
    params = policy.init(jax.random.PRNGKey(0))
    pretrained.save_pretrained(d / "backbone", params, policy, {"note": "test"}, {"note": "random init"})
    ecfg = enc_lib.EncoderConfig()
    enc = {"clip": enc_lib.init_clip_model(jax.random.PRNGKey(1), ecfg),
           "symbolic": enc_lib.init_symbolic(jax.random.PRNGKey(2), ecfg.embed_dim)}
    pretrained.save_encoder(d / "encoder", enc, ecfg)
    return d
