"""Scripted agents and plans: the recipe-graph planner, plan rows, the macro executor for
craft / smelt / place / equip, the privileged teacher, and planning-error injection / the LLM
planner.

    from moec_jax.scripted import plan_task, format_plan

Importing it loads nothing: a name is imported on first use.
"""
from __future__ import annotations

import importlib

_LAZY = {
    "MacroState": "moec_jax.scripted.macro",
    "macro_step": "moec_jax.scripted.macro",
    "LLMPlanner": "moec_jax.scripted.plan_errors",
    "PlanErrorConfig": "moec_jax.scripted.plan_errors",
    "PlanErrorInjector": "moec_jax.scripted.plan_errors",
    "replan": "moec_jax.scripted.plan_errors",
    "PlanningError": "moec_jax.scripted.planner",
    "Subgoal": "moec_jax.scripted.planner",
    "format_plan": "moec_jax.scripted.planner",
    "plan_array": "moec_jax.scripted.planner",
    "plan_target": "moec_jax.scripted.planner",
    "plan_task": "moec_jax.scripted.planner",
    "advance_pointer": "moec_jax.scripted.plans",
    "plan_row": "moec_jax.scripted.plans",
    "row_text": "moec_jax.scripted.plans",
    "TeacherState": "moec_jax.scripted.teacher",
    "init_teacher": "moec_jax.scripted.teacher",
    "teacher_policy": "moec_jax.scripted.teacher",
    "teacher_step": "moec_jax.scripted.teacher",
    "teacher_step_batch": "moec_jax.scripted.teacher",
}
_MODULES = ('dagger', 'macro', 'plan_errors', 'planner', 'plans', 'teacher')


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
