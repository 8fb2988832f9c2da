"""Benchmarks run by `veritas bench NAME [--json]`: medians and side-by-side ratios, never timed unit tests."""
