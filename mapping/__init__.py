"""mapping: state estimation, line-marking map, spots, occupancy, multi-patrol inspection, geo-referencing.
A pure library (docs/architecture.md, Rules)."""
