"""Benchmarks that print JSON: `python -m bench.NAME` from the repository root (bench/all.sh runs them all)."""
