"""Experiments that measure the learning core against the paper (no web or database layers)."""
