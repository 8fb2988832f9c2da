"""The `veritas` command line: one module per group of commands (flows/cli/*.py), the library doing the work.

The project environment (project-local homes, MUJOCO_GL, offline hub) is applied before anything heavy is imported;
commands import what they need inside their body so that `veritas --help` stays fast.
"""

from __future__ import annotations

from flows.shutdown import end_with_signals
from veritas_core.runtime_env import apply_project_env

apply_project_env()
end_with_signals()  # SIGTERM unwinds the command: the Prefect server it started stops with it

# Importing a command module registers its commands on `app`, in this order in --help.
from flows.cli import checks, sim, bench, policy, rollouts, data, experiment, runs, reliability, reference  # noqa: E402, F401, I001
from flows.cli.common import app, markdown_table  # noqa: E402
from flows.cli.runs import _percent  # noqa: E402

__all__ = ["_percent", "app", "markdown_table"]
