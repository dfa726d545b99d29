"""Shared fixtures. Rendering is headless (EGL) everywhere."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest

import ltbench  # noqa: F401  (registers the tasks)
from ltbench.core.registry import task_specs

TASK_IDS = sorted(task_specs())


@pytest.fixture(params=TASK_IDS)
def task_id(request: pytest.FixtureRequest) -> str:
    return str(request.param)
