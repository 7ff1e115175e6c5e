"""Sweeps: a TOML grid of simulation jobs, run in parallel processes into a resumable SQLite store.

``config`` (typed TOML configs), ``jobs`` (one simulation per job, keyed by a
config hash), ``store`` (SQLite results), ``runner`` (process pool or Ray),
``cli`` (``mtjax sweep run | status | example``). See docs/sweeps.md.
"""
