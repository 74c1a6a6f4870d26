"""Infrastructure: checkpoints (orbax, one format), device meshes and multi-host launch, metrics
(JSONL + TensorBoard), atomic host I/O with progress bars, boundary checks, typed configs with dotted
overrides, and the LLM HTTP client.  ``sharding`` is reached as a module.

Importing it loads nothing: a name is imported on first use.
"""
from __future__ import annotations

import importlib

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
_MODULES = ('checkpoint', 'checks', 'config', 'io', 'llm_client', 'metrics', 'sharding')


def __getattr__(name: str):
    if name in _MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name in _LAZY:
        module, _, attr = _LAZY[name].partition(":")
        value = getattr(importlib.import_module(module), attr or name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY) + list(_MODULES))


__all__ = sorted(_LAZY)
