"""Plans for `python -m experiments.queue --plan=experiments/plans/NAME.py` (see experiments/queue_lib.py)."""
