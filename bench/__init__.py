"""Benchmarks: scripts that print measured figures and write JSON under bench/results/."""
