"""Experiments and reports: greedy evaluation of any policy (``cav-eval``), the reference
comparison (``cav-compare``), the method and impairment tables (``cav-report``). It stands on
:mod:`training` (rollouts, collectors, the trainer) and the layers below; nothing imports it
except the benchmarks.
"""
