"""Scoring against ground truth: the metrics, the perception evaluation, the human-readable report."""
