"""Scripted agents and plans: the recipe-graph planner, plan rows, the macro executor for
craft / smelt / place / equip, the privileged teacher, and planning-error injection / the LLM
planner."""
