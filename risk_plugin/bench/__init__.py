"""Benchmarks and soaks (``risk-plugin bench ...``)."""
