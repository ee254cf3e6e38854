"""A scenario's world: the lot (generated, or imported from a surveyed layout), its appearance and the MuJoCo
scene with the robot, and the start views of its cameras."""

from __future__ import annotations


def build_world(scenario):
    """(lot, appearance, spec) of a scenario; raises ConfigError before anything is written."""
    from sim.world.appearance import resolve_appearance
    from sim.world.lot import generate_lot
    from sim.world.mjcf import world_spec

    lot_rng, app_rng = scenario.rngs()
    if scenario.layout_file:
        from sim.world.layout import lot_from_geojson

        lot = lot_from_geojson(scenario.layout_file, scenario.lot, lot_rng)
    else:
        lot = generate_lot(scenario.lot, lot_rng)
    appearance = resolve_appearance(scenario.appearance, lot, app_rng)
    spec = world_spec(lot, appearance, scenario.robot)
    spec.compile()  # fail here, not in the user's loader
    return lot, appearance, spec


def render_start_views(spec, scenario, lot) -> dict[str, bytes]:
    """``camera_<name>.png`` of every enabled camera from the start pose, anonymised (plates blurred)
    like every image the project writes to disk."""
    import cv2
    import numpy as np

    from perception.anonymize import Anonymizer
    from sim.backend import SimRobot
    from sim.sensors.factory import make_sensors

    model = spec.compile()
    rng_backend, rng_sensors = np.random.default_rng([scenario.seed, 11]).spawn(2)
    cams = [s for s in make_sensors(model, scenario.robot, rng_sensors) if s.field == "cameras"]
    robot = SimRobot(
        model,
        scenario.robot,
        rng_backend,
        (scenario.origin.lat, scenario.origin.lon),
        physics_dt=0.001,
        sensors=cams,
    )
    try:
        robot.set_pose(lot.start)
        labels = robot.label_images()
        anonymize = Anonymizer(cascades=())
        out = {}
        for name, img in robot.camera_images().items():
            seg = labels[name].to_seg_classes() if name in labels else None
            rgb, _ = anonymize(img.image, seg)
            _ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            out[f"camera_{name}.png"] = png.tobytes()
        return out
    finally:
        robot.close()
