"""sim: the MuJoCo twin — robot and lot models, sensor simulation, ground truth, the sim HAL backend,
the Gymnasium env, scenario runner, sweeps, tuning, datasets and scoring. Importing it registers
``spr/Patrol-v0``."""

import os

# Headless CPU rendering unless the user chose a GL backend (must be set before mujoco is imported).
os.environ.setdefault("MUJOCO_GL", "egl")
# numpy's OpenBLAS single-threaded unless the user chose otherwise (before numpy is imported): the stack's
# matrix products are small, and OpenBLAS's idle threads spin on the other cores, taking them from the
# renderer and the pipelined perception's worker (docs/architecture.md, pipelined perception).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


from gymnasium.envs.registration import register as _register
from gymnasium.envs.registration import registry as _registry

ENV_ID = "spr/Patrol-v0"

if ENV_ID not in _registry:
    _register(id=ENV_ID, entry_point="sim.env:PatrolEnv", max_episode_steps=None)
