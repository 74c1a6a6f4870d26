"""Scripted agents and plans: the recipe-graph planner, plan rows, the macro executor for
craft / smelt / place / equip, the privileged teacher, and planning-error injection / the LLM
planner.

    from moec_jax.scripted import plan_task, format_plan

Importing it loads nothing: a name is imported on first use.
"""
from __future__ import annotations

from moec_jax.infra.lazy import attach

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


__getattr__, __dir__, __all__ = attach(__name__, _LAZY, _MODULES)
