"""Long-running measurements (not tests); results go into docs/BENCHMARKS.md."""
