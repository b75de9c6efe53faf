"""The benchmark: the runner over suites x dimensions x levels, the per-episode result log and the tables."""
