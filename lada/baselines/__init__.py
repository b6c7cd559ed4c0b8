"""Baselines re-implemented for comparison (CLIP-RT*)."""
