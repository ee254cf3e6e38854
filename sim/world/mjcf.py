"""Lot + RobotConfig → MuJoCo world (an ``MjSpec``, and a self-contained ``world.xml`` on disk).

Names: ground ``static/ground/0``; markings ``marking/<id>``, or ``marking/<id>/<k>`` for the
pieces of a line split by wear gaps (k = 0… from p0 to p1; all pieces on the GT centre line, the first
starting at p0 and the last ending at p1); vehicle bodies ``vehicle/<id>`` (body frame = footprint centre
on the ground, x along the vehicle) with geoms ``vehicle/<id>/body`` (the full footprint box),
``vehicle/<id>/cabin`` and plates ``vehicle/<id>/plate/front`` / ``vehicle/<id>/plate/back``; structure
``static/<kind>/<id>`` (trees add ``static/tree/<id>/crown``; an indoor world's ceiling is
``static/ceiling/0``); the sun ``static/sun`` and the lamps ``static/lamp/<k>``; decorations (paint that is
not a lot marking: numbers, arrows, corner bars, hatching, crosswalks) ``marking/deco/<k>``. The robot is
attached by ``sim.world.robot_model.attach_robot`` under ``spr/...``.

Markings are visual only (contype = conaffinity = 0) and alone in geom group ``MARKING_GROUP``, thin
boxes whose top is ``MARKING_TOP`` above the ground. A ground texture, when the appearance has one,
is the PNG asset ``asphalt.png`` (written beside ``world.xml`` by :func:`write_world`).
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np

from robot.config import RobotConfig
from sim.world.appearance import PAINT_RGB, Appearance
from sim.world.lot import Lot

TEXTURE_FILE = "asphalt.png"
MARKING_HALF_THICKNESS = 0.001
MARKING_TOP = 0.0025
"""[m] top face of the marking boxes above the ground plane"""
MARKING_GROUP = 1
"""geom group of the markings and nothing else (visible by default in MuJoCo's viewer, like group 0), so a
range-only sensor can drop them by ``geomgroup``: sim.sensors.lidar"""
VEHICLE_CLEARANCE = 0.12
"""[m] vehicle body box bottom above the ground"""
PLATE_SIZE = (0.52, 0.12, 0.006)
"""[m] licence plate width, height, thickness"""
GROUND_GRID = 5.0
"""[m] side of the squares the ground plane is drawn as (a plane geom's third size) in a world lit by
directional lights only (sun, head light). MuJoCo draws a plane as a grid of such squares, up to 200 a
side, and lights it per vertex; a directional light lights a flat plane alike at every vertex, so the images
of a 5 m grid differ from those of a fine one by a colour level or two and the depth by under a millimetre,
while on a CPU renderer (llvmpipe) the 200 × 200 squares of a fine grid cost about half of a camera frame."""
GROUND_GRID_FINE = 0.1
"""[m] the same where the light on the ground changes across it: spot lights (lamps; a 0.5 m grid already
differs by 14 colour levels in a lamp's pool of light) and reflective floors (garage, wet ground)"""

LINE_RGB = PAINT_RGB
STATIC_RGBA = {
    "curb": (0.62, 0.62, 0.60, 1.0),
    "island": (0.45, 0.55, 0.38, 1.0),
    "pole": (0.35, 0.36, 0.38, 1.0),
    "building": (0.72, 0.64, 0.54, 1.0),
    "fence": (0.30, 0.31, 0.30, 1.0),
    "tree": (0.36, 0.25, 0.15, 1.0),
}


def _quat_z(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _r(x: float) -> float:
    """Round to 0.01 mm so that the XML text is short and stable."""
    return float(round(x, 5))


def world_spec(
    lot: Lot, appearance: Appearance, robot: RobotConfig | None = None, physics_dt: float | None = None
) -> mujoco.MjSpec:
    """The world as an MjSpec; ``robot`` attached at ``lot.start`` when given.

    ``spec.assets`` holds the texture.

    ``physics_dt`` [s] defaults to ``sim.world.robot_model.PHYSICS_DT``.
    """
    from sim.world.robot_model import PHYSICS_DT

    spec = mujoco.MjSpec()
    spec.modelname = "spr_lot"
    spec.option.timestep = physics_dt or PHYSICS_DT
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    gx0, gy0, gx1, gy1 = appearance.texture_bounds
    x0, y0, x1, y1 = lot.extent()
    spec.stat.center = [_r((x0 + x1) / 2), _r((y0 + y1) / 2), 0.0]
    spec.stat.extent = _r(max(x1 - x0, y1 - y0) / 2)
    spec.visual.map.znear = _r(0.02 / spec.stat.extent)  # 2 cm near plane
    spec.visual.map.zfar = _r(400.0 / spec.stat.extent)
    spec.visual.quality.shadowsize = appearance.shadowsize
    spec.visual.quality.offsamples = (
        0  # no MSAA: a real sensor has none, and it costs ~2/3 of a frame on llvmpipe
    )
    # Boxes as 2 triangles a face instead of 4×4 quads: the lights are directional, so a flat face shades
    # flat either way (the images differ in a few edge pixels) and an RGB-D frame renders ~25 % faster.
    spec.visual.quality.numquads = 1
    spec.visual.headlight.ambient = [_r(appearance.ambient * c) for c in appearance.ambient_rgb]
    spec.visual.headlight.diffuse = [0.1] * 3
    spec.visual.headlight.specular = [0.0] * 3
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960

    # sun
    d = appearance.sun_dir
    spec.worldbody.add_light(
        name="static/sun",
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        pos=[_r(spec.stat.center[0] - 50 * d[0]), _r(spec.stat.center[1] - 50 * d[1]), _r(-50 * d[2])],
        dir=[_r(c) for c in d],
        diffuse=[_r(appearance.sun_diffuse * c) for c in appearance.sun_rgb],
        specular=[0.1] * 3,
        castshadow=appearance.shadows,
    )
    if appearance.sky:
        spec.add_texture(
            name="static/sky",
            type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
            builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
            rgb1=list(appearance.sky_rgb[0]),
            rgb2=list(appearance.sky_rgb[1]),
            width=256,
            height=256,
        )
    # ground
    for k, lamp in enumerate(appearance.lamps):
        spec.worldbody.add_light(
            name=f"static/lamp/{k}",
            type=mujoco.mjtLightType.mjLIGHT_SPOT,
            pos=[_r(c) for c in lamp.pos],
            dir=[_r(c) for c in lamp.dir],
            diffuse=[_r(c) for c in lamp.rgb],
            specular=[0.2] * 3,
            cutoff=_r(lamp.cutoff_deg),
            exponent=2.0,
            attenuation=[1.0, 0.05, 0.0],
            castshadow=False,
        )
    ground = spec.add_material(
        name="static/asphalt",
        specular=_r(appearance.specular),
        shininess=0.1 if appearance.reflectance == 0 else 0.6,
        reflectance=_r(appearance.reflectance),
    )
    if appearance.texture is not None:
        spec.add_texture(name="static/asphalt", type=mujoco.mjtTexture.mjTEXTURE_2D, file=TEXTURE_FILE)
        ground.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "static/asphalt"
        ground.texrepeat = [1, 1]
        ground.texuniform = False
        spec.assets = {TEXTURE_FILE: texture_png(appearance)}
    else:
        ground.rgba = [*appearance.asphalt_rgb, 1.0]
    spec.worldbody.add_geom(
        name="static/ground/0",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        material="static/asphalt",
        pos=[_r((gx0 + gx1) / 2), _r((gy0 + gy1) / 2), 0.0],
        size=[
            _r((gx1 - gx0) / 2),
            _r((gy1 - gy0) / 2),
            GROUND_GRID_FINE if appearance.lamps or appearance.reflectance > 0 else GROUND_GRID,
        ],
        friction=[1.0, 0.005, 0.0001],
    )
    _add_markings(spec, lot, appearance)
    _add_decorations(spec, appearance)
    _add_statics(spec, lot)
    if appearance.ceiling is not None:
        spec.worldbody.add_geom(
            name="static/ceiling/0",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[_r((gx0 + gx1) / 2), _r((gy0 + gy1) / 2), _r(appearance.ceiling + 0.1)],
            size=[_r((gx1 - gx0) / 2), _r((gy1 - gy0) / 2), 0.1],
            rgba=[0.55, 0.55, 0.53, 1.0],
        )
    _add_vehicles(spec, lot)
    if robot is not None:
        from sim.world.robot_model import attach_robot

        attach_robot(
            spec,
            robot,
            spec.worldbody.add_frame(
                pos=[_r(lot.start.x), _r(lot.start.y), 0.0], quat=_quat_z(lot.start.yaw)
            ),
        )
    return spec


def marking_pieces(lot: Lot, appearance: Appearance) -> list[tuple[str, np.ndarray, np.ndarray, float, str]]:
    """(geom name, p0, p1, width, colour) for every painted piece, wear gaps removed."""
    out = []
    for m in lot.markings:
        gaps = appearance.marking_gaps.get(m.id, ())
        if not gaps:
            out.append((f"marking/{m.id}", m.p0, m.p1, m.width, m.color))
            continue
        u = (m.p1 - m.p0) / m.length
        bounds = [0.0] + [g for ab in gaps for g in ab] + [m.length]
        for k in range(len(bounds) // 2):
            s0, s1 = bounds[2 * k], bounds[2 * k + 1]
            out.append((f"marking/{m.id}/{k}", m.p0 + s0 * u, m.p0 + s1 * u, m.width, m.color))
    return out


def _add_markings(spec: mujoco.MjSpec, lot: Lot, appearance: Appearance) -> None:
    asphalt = np.array(appearance.asphalt_rgb)
    for name, a, b, width, colour in marking_pieces(lot, appearance):
        mid = name.split("/")[1]
        f = appearance.marking_fade.get(mid, 0.0)
        paint = appearance.paint_rgb.get(colour, LINE_RGB[colour])
        rgb = (1 - f) * np.array(paint) + f * asphalt
        c = (a + b) / 2
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        spec.worldbody.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[_r(c[0]), _r(c[1]), _r(MARKING_TOP - MARKING_HALF_THICKNESS)],
            quat=_quat_z(yaw),
            size=[_r(np.linalg.norm(b - a) / 2), _r(width / 2), MARKING_HALF_THICKNESS],
            rgba=[_r(v) for v in rgb] + [1.0],
            contype=0,
            conaffinity=0,
            group=MARKING_GROUP,
        )


def _add_decorations(spec: mujoco.MjSpec, appearance: Appearance) -> None:
    for k, d in enumerate(appearance.decorations):
        a, b = np.asarray(d.p0), np.asarray(d.p1)
        c = (a + b) / 2
        spec.worldbody.add_geom(
            name=f"marking/deco/{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[_r(c[0]), _r(c[1]), _r(MARKING_TOP - MARKING_HALF_THICKNESS)],
            quat=_quat_z(math.atan2(b[1] - a[1], b[0] - a[0])),
            size=[_r(np.linalg.norm(b - a) / 2), _r(d.width / 2), MARKING_HALF_THICKNESS],
            rgba=[_r(v) for v in d.rgb] + [1.0],
            contype=0,
            conaffinity=0,
            group=MARKING_GROUP,
        )


def _add_statics(spec: mujoco.MjSpec, lot: Lot) -> None:
    for s in lot.statics:
        name = f"static/{s.kind}/{s.id}"
        rgba = list(STATIC_RGBA.get(s.kind, (0.5, 0.5, 0.5, 1.0)))
        if s.shape == "box":
            spec.worldbody.add_geom(
                name=name,
                type=mujoco.mjtGeom.mjGEOM_BOX,
                pos=[_r(s.center[0]), _r(s.center[1]), _r(s.height / 2)],
                quat=_quat_z(s.yaw),
                size=[_r(s.size[0] / 2), _r(s.size[1] / 2), _r(s.height / 2)],
                rgba=rgba,
            )
        else:
            spec.worldbody.add_geom(
                name=name,
                type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                pos=[_r(s.center[0]), _r(s.center[1]), _r(s.height / 2)],
                size=[_r(s.size[0] / 2), _r(s.height / 2), 0.0],
                rgba=rgba,
            )
            if s.kind == "tree":
                spec.worldbody.add_geom(
                    name=f"{name}/crown",
                    type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
                    pos=[_r(s.center[0]), _r(s.center[1]), _r(s.height + 1.0)],
                    size=[1.6, 1.6, 1.4],
                    rgba=[0.20, 0.40, 0.18, 1.0],
                )


def _add_vehicles(spec: mujoco.MjSpec, lot: Lot) -> None:
    pw, ph, pt = PLATE_SIZE
    for v in lot.vehicles:
        body = spec.worldbody.add_body(
            name=f"vehicle/{v.id}", pos=[_r(v.center[0]), _r(v.center[1]), 0.0], quat=_quat_z(v.yaw)
        )
        hb = 0.55 * (v.height - VEHICLE_CLEARANCE)
        body.add_geom(
            name=f"vehicle/{v.id}/body",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[0.0, 0.0, _r(VEHICLE_CLEARANCE + hb / 2)],
            size=[_r(v.length / 2), _r(v.width / 2), _r(hb / 2)],
            rgba=[*v.color, 1.0],
        )
        hc = v.height - VEHICLE_CLEARANCE - hb
        body.add_geom(
            name=f"vehicle/{v.id}/cabin",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[_r(-0.06 * v.length), 0.0, _r(VEHICLE_CLEARANCE + hb + hc / 2)],
            size=[_r(0.27 * v.length), _r(0.45 * v.width), _r(hc / 2)],
            rgba=[0.10, 0.12, 0.15, 1.0],
        )
        zp = VEHICLE_CLEARANCE + 0.35 * hb
        for side in v.plates:
            sgn = 1.0 if side == "front" else -1.0
            body.add_geom(
                name=f"vehicle/{v.id}/plate/{side}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                pos=[_r(sgn * (v.length / 2 + pt / 2)), 0.0, _r(zp)],
                size=[pt / 2, pw / 2, ph / 2],
                rgba=[0.95, 0.95, 0.92, 1.0],
                contype=0,
                conaffinity=0,
            )


def texture_png(appearance: Appearance) -> bytes:
    """The ground texture as PNG bytes (deterministic for the same array)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(appearance.texture[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding of the ground texture failed")
    return buf.tobytes()


def write_world(folder: str | Path, spec: mujoco.MjSpec) -> Path:
    """Write ``world.xml`` (and its texture PNG) into ``folder`` atomically; returns the XML path."""
    from sim.runs.outputs import atomic_write_bytes, atomic_write_text

    folder = Path(folder)
    for name, data in (spec.assets or {}).items():
        atomic_write_bytes(folder / name, data)
    return atomic_write_text(folder / "world.xml", spec.to_xml())
