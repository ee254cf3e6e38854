"""Scenario sweeps: many runs of one job over axes of scenario fields, headless, on a local
process pool or a Ray cluster, with one CSV row per finished run, resume, and a report.

Modules: :mod:`spec` (sweep files and their expansion into runs), :mod:`jobs` (what one run does),
:mod:`results` (the append-only results table), :mod:`local` and :mod:`ray_backend` (executors),
:mod:`runner` (orchestration), :mod:`report` (tables and plots); the scaling figures are
:mod:`sim.bench.sweep`'s.
"""
