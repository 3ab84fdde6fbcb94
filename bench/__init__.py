"""Benchmarks; each module prints a table against its peers measured in the same run."""
