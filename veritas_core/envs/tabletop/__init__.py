"""The embedded MuJoCo tabletop suite mirroring SimplerEnv's four WidowX/Bridge tasks."""

from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.envs.tabletop.layouts import fixed_layout, random_layout
from veritas_core.envs.tabletop.tasks import TASKS, TaskSpec

__all__ = ["TASKS", "TabletopEnv", "TaskSpec", "fixed_layout", "random_layout"]
