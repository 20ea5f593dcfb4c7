"""Evaluation and inspection of trained runs: ``lapp eval``, ``compare``, ``play``, ``plot`` and ``export``.

Everything here reads a run directory only (its ``spec.toml`` and checkpoints).  The metrics are the
segment metrics of ``lapp_cli.metrics`` evaluated over whole episodes: one definition each in the codebase.
Importing this package is cheap; torch, MuJoCo and matplotlib are imported by the functions that use them.
"""
