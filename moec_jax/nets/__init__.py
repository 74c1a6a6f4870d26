"""Networks: the policy (frozen backbone phi + action heads, Eq. 11), the context encoder f_enc
(App. A.2) with its clip buffer and symbolic features, the encoder's training data, and the
shipped checkpoints of both (:mod:`moec_jax.nets.pretrained`)."""
