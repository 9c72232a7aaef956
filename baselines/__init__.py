"""Runnable baselines: the paper's controller (``python -m baselines.scripted``) and the
leader-choice heuristics it can run with (``--leader-rule``, ``--slot-assignment``)."""
