"""Benchmarks: `python -m experiments.bench NAME [flags]`, one module per NAME in this package.

Each prints ratios against a baseline measured in the same run (the C engine, MuJoCo's OpenGL renderer,
the original's formulas, ...).
"""
