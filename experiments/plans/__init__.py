"""Plans for `python -m experiments.queue --plan=experiments/plans/NAME.py` (see experiments/lib/queue_lib.py)."""
