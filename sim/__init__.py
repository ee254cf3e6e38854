"""sim: the MuJoCo twin — robot and lot models, sensor simulation, ground truth, the sim HAL backend,
the Gymnasium env, scenario runner, sweeps, tuning, datasets and scoring. Importing it registers
``spr/Patrol-v0``."""
