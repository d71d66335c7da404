"""Judging moves (docs/design.md §7): metrics from trajectories and method comparisons."""
