"""The embedded MuJoCo tabletop suite mirroring SimplerEnv's four WidowX/Bridge tasks."""

from veritas_core.envs.registry import register_env
from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.envs.tabletop.tasks import TASKS, TaskSpec, fixed_layout, random_layout

register_env("tabletop")(TabletopEnv)

__all__ = ["TASKS", "TabletopEnv", "TaskSpec", "fixed_layout", "random_layout"]
