"""Frozen BEVFusion-style BEV encoder and its feature cache."""
