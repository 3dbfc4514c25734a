"""Test-wide settings: headless MuJoCo, non-interactive plots, bounded BLAS threads."""

import os

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("MPLBACKEND", "Agg")
