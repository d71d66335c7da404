"""Judging moves (DESIGN.md §7): metrics from trajectories and method comparisons."""
