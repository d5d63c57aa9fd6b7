"""Benchmarks that print timings: ``python -m cbc_ros.bench <name> [options]`` (see ``__main__``).

Timings live here, never in tests.
"""
