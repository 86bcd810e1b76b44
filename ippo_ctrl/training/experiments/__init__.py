"""Experiments over the library: grids of training runs on Ray, baselines, reports."""
