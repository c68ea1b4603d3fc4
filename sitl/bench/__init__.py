"""rov-bench: benchmarks that print numbers and write JSON (one module per bench)."""
