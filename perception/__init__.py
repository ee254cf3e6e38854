"""perception: pure image/scan → metric-geometry stages (DESIGN.md §9). Imports neither sim, robot, MuJoCo nor rerun."""
