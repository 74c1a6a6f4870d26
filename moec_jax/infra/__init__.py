"""Infrastructure: checkpoints (orbax, one format), device meshes and multi-host launch, metrics
(JSONL + TensorBoard), atomic host I/O with progress bars, boundary checks, typed configs with dotted
overrides, and the LLM HTTP client.  ``sharding`` is reached as a module.

Importing it loads nothing: a name is imported on first use.
"""
from __future__ import annotations

from moec_jax.infra.lazy import attach

_LAZY = {
    "MANIFEST": "moec_jax.infra.checkpoint",
    "CheckpointError": "moec_jax.infra.checkpoint",
    "load_manifest": "moec_jax.infra.checkpoint",
    "restore_checkpoint": "moec_jax.infra.checkpoint",
    "save_checkpoint": "moec_jax.infra.checkpoint",
    "writable_dir": "moec_jax.infra.checks",
    "writable_file": "moec_jax.infra.checks",
    "ConfigError": "moec_jax.infra.config",
    "apply_overrides": "moec_jax.infra.config",
    "from_dict": "moec_jax.infra.config",
    "to_dict": "moec_jax.infra.config",
    "Progress": "moec_jax.infra.io",
    "cpu_kind": "moec_jax.infra.io",
    "cpu_model": "moec_jax.infra.io",
    "git_commit": "moec_jax.infra.io",
    "json_safe": "moec_jax.infra.io",
    "write_atomic": "moec_jax.infra.io",
    "write_json": "moec_jax.infra.io",
    "ChatClient": "moec_jax.infra.llm_client",
    "LLMConfig": "moec_jax.infra.llm_client",
    "LLMError": "moec_jax.infra.llm_client",
    "MetricsLogger": "moec_jax.infra.metrics",
    "NullLogger": "moec_jax.infra.metrics",
    "open_logger": "moec_jax.infra.metrics",
    "read_jsonl": "moec_jax.infra.metrics",
    "read_tensorboard": "moec_jax.infra.metrics",
}
_MODULES = ("checkpoint", "checks", "config", "io", "lazy", "llm_client", "metrics", "prng", "sharding")


__getattr__, __dir__, __all__ = attach(__name__, _LAZY, _MODULES)
