"""Shared by the tests and the doctests: MuJoCo renders headless through EGL (no display, no OSMesa here)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
