"""dm_control tasks of the project, loaded by name: ``tasks.load("crawler", "forward")``."""

from __future__ import annotations

import importlib
import os
from typing import Any

# Training is headless: without a display, tell dm_control not to probe for an OpenGL renderer
# (its GLFW probe prints a warning on every import). Set MUJOCO_GL yourself to render.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "disable"

# domain -> (module, {task name: constructor name})
_DOMAINS = {
    "crawler": ("tasks.crawler", {"forward": "forward"}),
    "lqr": ("tasks.lqr", {"regulate": "regulate"}),
}


def domains() -> dict[str, tuple[str, ...]]:
    """Every domain with its task names."""
    return {name: tuple(tasks) for name, (_, tasks) in _DOMAINS.items()}


def load(domain_name: str, task_name: str | None = None, task_kwargs: dict[str, Any] | None = None,
         environment_kwargs: dict[str, Any] | None = None):
    """Build the environment ``domain_name/task_name``; the domain's only task when ``task_name`` is None."""
    if domain_name not in _DOMAINS:
        raise ValueError(f"unknown domain {domain_name!r}; known: {', '.join(_DOMAINS)}")
    module_name, constructors = _DOMAINS[domain_name]
    if task_name is None:
        task_name = next(iter(constructors))
    if task_name not in constructors:
        raise ValueError(f"unknown task {task_name!r} of domain {domain_name!r}; known: {', '.join(constructors)}")
    constructor = getattr(importlib.import_module(module_name), constructors[task_name])
    kwargs = dict(task_kwargs or {})
    if environment_kwargs is not None:
        kwargs["environment_kwargs"] = environment_kwargs
    try:
        return constructor(**kwargs)
    except TypeError as error:  # an unknown keyword argument
        raise ValueError(f"bad arguments for {domain_name}/{task_name}: {error}") from None
