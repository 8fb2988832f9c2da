"""Envs by name, so configs and workers can build one from plain data (a name, a task, keyword options)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from veritas_core.envs.base import Env
from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.envs.tabletop.tasks import TASKS

ENV_REGISTRY: dict[str, Callable[..., Env]] = {}


def register_env(name: str):
    def decorator(factory: Callable[..., Env]) -> Callable[..., Env]:
        if name in ENV_REGISTRY:
            raise ValueError(f"env {name!r} is already registered")
        ENV_REGISTRY[name] = factory
        return factory

    return decorator


def make_env(task: str, *, env: str = "tabletop", **options: Any) -> Env:
    """Build env `env` for `task`. The built-in suite enters the registry on first use (its module is heavy:
    MuJoCo), another env by `register_env` from its own module."""
    if "tabletop" not in ENV_REGISTRY:
        ENV_REGISTRY["tabletop"] = TabletopEnv
    if env not in ENV_REGISTRY:
        raise ValueError(f"unknown env {env!r}; registered: {', '.join(sorted(ENV_REGISTRY))}")
    return ENV_REGISTRY[env](task, **options)


def suite_camera(task: str, image_size: int, env: str = "tabletop"):
    """The camera the verifiers project into: read off a built env of the suite (fixed across its tasks)."""
    built = make_env(task, env=env, image_size=image_size, render=False)
    try:
        return built.camera
    finally:
        built.close()


def task_names(env: str = "tabletop") -> list[str]:
    if env != "tabletop":
        raise ValueError(f"unknown env {env!r}")
    return list(TASKS)
