"""The controller at run time (Sec. 3.1-3.3): the jitted scan over vmapped worlds, failure
detection (App. A.3), the judge as a host callback (Eq. 8) and the attribution log (Fig. 4).

    from moec_jax.control import ControllerSpec, ControllerParams, init_carry, run_controller

``run_controller`` is :func:`moec_jax.control.controller.run` (``steps`` controller steps in one scan).

Importing it loads nothing: a name is imported on first use.
"""
from __future__ import annotations

from moec_jax.infra.lazy import attach

_LAZY = {
    "AttributionLog": "moec_jax.control.attribution",
    "ControllerCarry": "moec_jax.control.controller",
    "ControllerParams": "moec_jax.control.controller",
    "ControllerSpec": "moec_jax.control.controller",
    "carry_from_states": "moec_jax.control.controller",
    "context_clip": "moec_jax.control.controller",
    "expert_usage": "moec_jax.control.controller",
    "init_carry": "moec_jax.control.controller",
    "FailureConfig": "moec_jax.control.failure",
    "FailureContext": "moec_jax.control.failure",
    "FailureParams": "moec_jax.control.failure",
    "FailureTracker": "moec_jax.control.failure",
    "init_tracker": "moec_jax.control.failure",
    "make_context": "moec_jax.control.failure",
    "JudgeCallback": "moec_jax.control.judge",
    "JudgeOutput": "moec_jax.control.judge",
    "LLMJudge": "moec_jax.control.judge",
    "RuleJudge": "moec_jax.control.judge",
    "make_judge": "moec_jax.control.judge",
    "run_controller": "moec_jax.control.controller:run",
}
_MODULES = ('attribution', 'controller', 'failure', 'judge')


__getattr__, __dir__, __all__ = attach(__name__, _LAZY, _MODULES)
