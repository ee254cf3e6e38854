"""mapping: state estimation, line-marking map, spots, occupancy, geo-referencing (DESIGN.md §10). Pure library."""
