"""Metrics exactly as SPEC §4 (formulas in docs/metrics.md). They compare a reconstruction
with ground truth, so only benchmarks and evaluation call them, never the stages."""
