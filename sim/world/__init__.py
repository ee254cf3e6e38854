"""The world: procedural lots, imported layouts, appearance, timelines, the patrol route, the
robot's MJCF model and the lot's MuJoCo scene, ground truth."""
