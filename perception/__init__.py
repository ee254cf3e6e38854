"""perception: pure image/scan → metric-geometry stages. Imports neither sim, robot, MuJoCo nor rerun
(docs/architecture.md, Rules)."""
