import os

# Headless rendering on the CPU for every test (before anything imports mujoco).
os.environ.setdefault("MUJOCO_GL", "egl")
