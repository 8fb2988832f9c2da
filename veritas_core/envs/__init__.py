"""Environments behind one protocol (`base.Env`): the embedded MuJoCo tabletop suite, or a real robot."""

from veritas_core.envs.base import ACTION_DIM, STATE_DIM, Env, InvalidActionError, Observation, StepResult
from veritas_core.envs.registry import make_env, register_env, task_names

__all__ = [
    "ACTION_DIM",
    "STATE_DIM",
    "Env",
    "InvalidActionError",
    "Observation",
    "StepResult",
    "make_env",
    "register_env",
    "task_names",
]
