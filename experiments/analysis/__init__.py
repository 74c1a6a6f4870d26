"""Analyses of finished runs: arm comparisons, routing radius, merge keys, expert curves, deaths, first experts."""
