"""Sensor timing and a stand-in scene to time them on.

:func:`bench_sensors` times every sensor path on a given model (``spr bench sim --sensors``
runs it on the default scenario's world).
:func:`sensor_rig_xml` writes a minimal robot stand-in (body ``spr/chassis``, cameras ``spr/camera_<name>``,
sites ``spr/lidar`` / ``spr/lrf``) that follows the robot-model naming and camera conventions, and
:func:`bench_scene_xml` a parking lot of a few hundred geoms around it, for when no generated world is at hand.
"""

from __future__ import annotations

import time
from functools import partial

import mujoco
import numpy as np

from perception.geometry import rot_rpy
from robot.config import RobotConfig
from sim.sensors.camera import mount_to_mujoco_camera, mujoco_fovy_deg
from sim.world.robot_model import mujoco_quat


def _f(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def sensor_rig_xml(
    cfg: RobotConfig,
    x: float = 0.0,
    y: float = 0.0,
    yaw: float = 0.0,
    with_wheel: bool = True,
    extra_xml: str = "",
) -> str:
    """MJCF ``<body>`` of a static robot stand-in at (x [m], y [m], yaw [rad]) carrying cfg's sensors.

    The chassis box (``spr/body``) and a wheel body (``spr/wheel_rl``) let tests check self-exclusion;
    ``extra_xml`` is inserted inside the chassis body.
    """
    g = cfg.geometry
    parts = [
        f'<body name="spr/chassis" pos="{_f([x, y, 0.0])}" quat="{_f(mujoco_quat(rot_rpy(0, 0, yaw)))}">'
    ]
    hx = 0.5 * g.body_length
    parts.append(
        f'<geom name="spr/body" type="box" pos="{_f([hx - g.rear_overhang, 0, 0.5])}" size="{_f([hx, 0.5 * g.body_width, 0.25])}" '
        'rgba="0.8 0.8 0.8 1"/>'
    )
    if with_wheel:
        parts.append(
            f'<body name="spr/wheel_rl" pos="{_f([0, 0.5 * g.track, g.tire_radius])}"><geom name="spr/wheel_rl" type="cylinder" '
            f'size="{_f([g.tire_radius, 0.5 * g.tire_width])}" quat="0.70710678 0.70710678 0 0" rgba="0.1 0.1 0.1 1"/></body>'
        )
    for cam in cfg.sensors.cameras:
        pos, quat = mount_to_mujoco_camera(cam.mount.to_mount())
        parts.append(
            f'<camera name="spr/camera_{cam.name}" pos="{_f(pos)}" quat="{_f(quat)}" fovy="{mujoco_fovy_deg(cam.intrinsics()):.9g}"/>'
        )
    for name, mc in (("lidar", cfg.sensors.lidar.mount), ("lrf", cfg.sensors.lrf.mount)):
        m = mc.to_mount()
        parts.append(
            f'<site name="spr/{name}" pos="{_f(m.translation)}" quat="{_f(mujoco_quat(m.rotation))}" size="0.03"/>'
        )
    parts.append(extra_xml)
    parts.append("</body>")
    return "\n".join(parts)


def bench_scene_xml(
    cfg: RobotConfig, rows: int = 4, stalls: int = 16, seed: int = 0, shadows: bool = True
) -> str:
    """A lot of ``rows`` × ``stalls`` perpendicular stalls (2.5 × 5 m), ~2/3 occupied by 7-geom box cars,
    lamp posts, curbs and two buildings (~300 geoms for the defaults), with the rig in the first aisle."""
    rng = np.random.default_rng(seed)
    w, length, aisle = 2.5, 5.0, 7.0
    lot_w = stalls * w
    xml = [
        '<mujoco model="sensor_bench">',
        f'<visual><global offwidth="1280" offheight="960"/><quality shadowsize="{2048 if shadows else 0}"/></visual>',
        "<asset>",
        '<texture name="asphalt" type="2d" builtin="flat" rgb1="0.3 0.3 0.32" rgb2="0.25 0.25 0.27" mark="random" '
        'random="0.3" markrgb="0.4 0.4 0.4" width="256" height="256"/>',
        '<material name="asphalt" texture="asphalt" texrepeat="40 40"/>',
        "</asset>",
        "<worldbody>",
        f'<light name="sun" directional="true" pos="0 0 50" dir="-0.4 -0.3 -1" castshadow="{"true" if shadows else "false"}"/>',
        '<geom name="static/ground/0" type="plane" size="100 100 0.1" material="asphalt"/>',
    ]
    mid = 0
    car = 0
    for r in range(rows):
        y0 = aisle + r * (2 * length if r % 2 else length) + (r // 2) * aisle
        for s in range(stalls + 1):
            xs = -lot_w / 2 + s * w
            xml.append(
                f'<geom name="marking/{mid}" type="box" pos="{_f([xs, y0 + length / 2, 0.002])}" size="{_f([0.05, length / 2, 0.002])}" '
                'rgba="0.95 0.95 0.9 1" contype="0" conaffinity="0"/>'
            )
            mid += 1
        for s in range(stalls):
            if rng.random() > 0.67:
                continue
            cx = -lot_w / 2 + (s + 0.5) * w + rng.normal(0, 0.1)
            cy = y0 + length / 2 + rng.normal(0, 0.1)
            cl, cw = rng.uniform(3.8, 4.8), rng.uniform(1.6, 1.85)
            col = _f(rng.uniform(0.1, 0.9, 3))
            xml.append(
                f'<body name="vehicle/{car}" pos="{_f([cx, cy, 0])}" euler="0 0 {90 + rng.normal(0, 3):.4g}">'
            )
            xml.append(
                f'<geom name="vehicle/{car}/body" type="box" pos="0 0 0.6" size="{_f([cl / 2, cw / 2, 0.35])}" rgba="{col} 1"/>'
            )
            xml.append(
                f'<geom name="vehicle/{car}/cabin" type="box" pos="-0.2 0 1.15" size="{_f([cl / 4, cw / 2 - 0.05, 0.22])}" rgba="0.2 0.25 0.3 1"/>'
            )
            for k, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
                xml.append(
                    f'<geom name="vehicle/{car}/wheel{k}" type="cylinder" pos="{_f([sx * (cl / 2 - 0.7), sy * (cw / 2 - 0.1), 0.32])}" '
                    'size="0.32 0.1" euler="90 0 0" rgba="0.05 0.05 0.05 1"/>'
                )
            xml.append(
                f'<geom name="vehicle/{car}/plate" type="box" pos="{_f([cl / 2 + 0.005, 0, 0.45])}" size="0.005 0.26 0.06" rgba="1 1 1 1"/>'
            )
            xml.append("</body>")
            car += 1
        xml.append(
            f'<geom name="static/curb/{r}" type="box" pos="{_f([0, y0 + length + 0.15, 0.075])}" size="{_f([lot_w / 2, 0.15, 0.075])}" rgba="0.6 0.6 0.6 1"/>'
        )
        for p in range(5):
            xml.append(
                f'<geom name="static/pole/{r * 5 + p}" type="cylinder" pos="{_f([-lot_w / 2 + p * lot_w / 4, y0 + length + 0.15, 3.0])}" '
                'size="0.08 3.0" rgba="0.4 0.4 0.45 1"/>'
            )
    xml.append(
        f'<geom name="static/building/0" type="box" pos="{_f([0, -8, 4])}" size="{_f([lot_w / 2, 3, 4])}" rgba="0.7 0.6 0.5 1"/>'
    )
    xml.append(
        f'<geom name="static/building/1" type="box" pos="{_f([lot_w / 2 + 8, 20, 4])}" size="3 20 4" rgba="0.6 0.6 0.65 1"/>'
    )
    xml.append(sensor_rig_xml(cfg, x=-lot_w / 2 + 4.0, y=aisle / 2, yaw=0.0))
    xml += ["</worldbody>", "</mujoco>"]
    return "\n".join(xml)


def median_ms(fn, repeats: int, setup=None) -> tuple[float, float]:
    """Median wall and process-CPU time [ms] of ``fn`` (CPU time counts the renderer's threads too);
    ``setup``, if given, runs untimed before every call."""
    if setup is not None:
        setup()
    fn()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        if setup is not None:
            setup()
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def bench_sensors(model: mujoco.MjModel, data: mujoco.MjData, cfg: RobotConfig, repeats: int = 10) -> dict:
    """Median wall time [ms] of each sensor path, keys like ``camera/front/rgb_shadows_ms``, and the
    process CPU time of the same call under ``..._cpu_ms`` (less sensitive to a busy machine).

    Per enabled camera: RGB render with and without shadows (noise-free; also with multisampling off,
    ``..._msaa0``), photometric noise, label
    image, depth render and depth noise (whether or not the camera has depth configured), full
    ``sample``. LiDAR and LRF: one full scan each. Also ``ngeom`` and the beam counts.
    """
    from sim.sensors.camera import CameraSensor
    from sim.sensors.factory import make_sensors

    mujoco.mj_forward(model, data)
    rng = np.random.default_rng(0)
    out: dict = {"ngeom": int(model.ngeom), "repeats": int(repeats)}

    def put(key: str, fn, n: int = repeats) -> None:
        out[f"{key}_ms"], out[f"{key}_cpu_ms"] = median_ms(fn, n)

    sensors = make_sensors(model, cfg, rng)
    try:
        for s in sensors:
            if isinstance(s, CameraSensor):
                key = f"camera/{s.name}"
                out[f"{key}/resolution"] = f"{s.intrinsics.width}x{s.intrinsics.height}"
                flags = s.renderer.scene.flags
                shadow = mujoco.mjtRndFlag.mjRND_SHADOW
                orig = flags[shadow]
                for on in (True, False):
                    flags[shadow] = on
                    put(f"{key}/rgb_{'shadows' if on else 'noshadows'}", partial(s.render_rgb, data))
                flags[shadow] = orig
                fast = CameraSensor(model, s.cfg, np.random.default_rng(0), msaa_samples=0)
                try:
                    for on in (True, False):
                        fast.renderer.scene.flags[shadow] = on
                        put(
                            f"{key}/rgb_{'shadows' if on else 'noshadows'}_msaa0",
                            partial(fast.render_rgb, data),
                        )
                finally:
                    fast.close()
                rgb = s.render_rgb(data)
                put(f"{key}/photometric_noise", partial(s._apply_photometric, rgb))
                put(f"{key}/label", partial(s.label_image, model, data))
                put(f"{key}/depth_render", partial(s.render_depth, data))
                depth = s.render_depth(data)
                put(f"{key}/depth_noise", partial(s.depth_noise, depth))
                put(f"{key}/sample", partial(s.sample, model, data, 0.0))
            else:
                out[f"{s.name}/beams"] = int(s.caster.n)
                put(f"{s.name}/scan", partial(s.sample, model, data, 0.0), max(repeats, 50))
    finally:
        for s in sensors:
            s.close()
    return out


if __name__ == "__main__":  # MUJOCO_GL=egl python -m sim.bench.sensors : time the stand-in lot
    import json

    cfg = RobotConfig()
    m = mujoco.MjModel.from_xml_string(bench_scene_xml(cfg))
    print(json.dumps(bench_sensors(m, mujoco.MjData(m), cfg), indent=1))
