"""Diagnostics: commands that explain a result (failure maps, paired comparisons, probes, traces)."""
