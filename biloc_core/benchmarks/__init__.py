"""Benchmark scripts: each prints its numbers and can write them as JSON (figures in docs/BENCHMARKS.md)."""
