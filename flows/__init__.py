"""Prefect flows composing `tasks/` into flywheel rounds (the paper's Algorithm 1), and the `veritas` CLI."""
