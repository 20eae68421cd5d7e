"""Benchmarks (not tests): wall-time figures of the parts that bound a campaign's cost.

- :mod:`drifteval.bench.plant`: plant throughput (simulated seconds per wall second, one core)
  and the JIT compile time of ``plant.advance``, cold and with the persistent cache.
"""
