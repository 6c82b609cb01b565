"""Metrics, answer scoring, baselines and the paper's experiments."""
