"""Simulated 2D horizontal LiDAR and the planar ray caster it shares with the LRF.

Beams leave the site ``spr/lidar`` (site frame = sensor body frame) in its x–y plane, beam angle measured
from site x about site z, cast with one ``mujoco.mj_multiRay`` per scan. The robot's own geoms are
never hit: the site's body is excluded in the ray call, geom groups holding only robot geoms are
dropped by ``geomgroup``, and any ray that still hits a robot geom (one in a group shared with the
world) is continued past it.

The LiDAR, which measures range only, also drops the markings' group (``sim.world.mjcf.MARKING_GROUP``, where
it holds markings alone): paint is ground to it, and a beam that reaches the ground returns the plane's
range, 2.5 mm farther than the paint's top. That takes 156 of the default lot's 365 world geoms out of
every beam's test. The LRF keeps them: their reflectivity is what it measures.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from robot.config import LidarConfig
from robot.hal import LaserScan


def beam_angles(fov_deg: float, resolution_deg: float) -> tuple[float, float, int]:
    """(angle_min [rad], increment [rad], beam count) of a scan centred on the sensor x axis.

    A full circle has ``360 / res`` beams (no duplicate at ±180°); a sector ``fov / res + 1`` beams.
    """
    inc = math.radians(resolution_deg)
    if fov_deg >= 360.0 - 1e-9:
        n = int(round(360.0 / resolution_deg))
        return -math.pi, 2.0 * math.pi / n, n
    n = int(round(fov_deg / resolution_deg)) + 1
    return -0.5 * inc * (n - 1), inc, n


def droppable_groups(model: mujoco.MjModel, skip_geom: np.ndarray) -> np.ndarray | None:
    """``geomgroup`` mask for ``mj_ray``/``mj_multiRay`` that drops every geom group holding only geoms of
    ``skip_geom`` (bool per geom).

    A group is dropped only if no other geom is in it (MuJoCo clamps a geom's group to 0..mjNGROUP-1, and
    never drops planes and height fields by group), so the mask removes those geoms and nothing else; any
    in a shared group (say group 0) stay visible to MuJoCo. None when no group can be dropped.
    sim.world.robot_model puts the robot in groups 2–3, sim.world.mjcf the markings in group 1 and the
    rest in 0.
    """
    group = np.clip(model.geom_group, 0, mujoco.mjNGROUP - 1)
    mask = np.ones(mujoco.mjNGROUP, dtype=np.uint8)
    for k in range(mujoco.mjNGROUP):
        in_k = group == k
        if in_k.any() and not (in_k & ~skip_geom).any():
            mask[k] = 0
    return mask if not mask.all() else None


def marking_geoms(model: mujoco.MjModel) -> np.ndarray:
    """Bool per geom: named ``marking/...`` (painted lines, sim.world.mjcf)."""
    return np.array(
        [(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith("marking/")
         for g in range(model.ngeom)], dtype=bool,
    )  # fmt: skip


class PlanarRayCaster:
    """Casts a fixed fan of rays in a site's x–y plane; preallocates every buffer once.

    Robot geoms are removed by MuJoCo through ``geomgroup`` where their groups hold only robot geoms
    (:func:`droppable_groups`); any robot geom a ray still hits is passed through in a Python loop.
    ``ignore_geom`` (bool per geom) adds world geoms the caster may skip where their groups hold nothing
    else (the LiDAR's markings); where they share a group with other geoms they are hit as usual.
    ``normals=False`` skips MuJoCo's surface normals (a range-only sensor has no use for them).
    """

    MAX_PASSES = 4  # robot geoms a single ray may pass through

    def __init__(
        self,
        model: mujoco.MjModel,
        site: str,
        angle_min: float,
        increment: float,
        n: int,
        cutoff: float,
        ignore_geom: np.ndarray | None = None,
        normals: bool = True,
    ):
        self.site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
        if self.site_id < 0:
            raise ValueError(f"site '{site}' not in the model")
        self.n = n
        self.cutoff = float(cutoff)
        a = angle_min + increment * np.arange(n)
        self.local_dirs = np.column_stack([np.cos(a), np.sin(a), np.zeros(n)])
        body = int(model.site_bodyid[self.site_id])
        self.exclude_body = body if body > 0 else -1
        root = int(model.body_rootid[body])
        # Geoms of the robot: every body in the kinematic tree that carries the sensor.
        self.robot_geom = (
            (model.body_rootid[model.geom_bodyid] == root) if body > 0 else np.zeros(model.ngeom, bool)
        )
        skip = self.robot_geom if ignore_geom is None else self.robot_geom | ignore_geom
        self.geomgroup = droppable_groups(model, skip)
        self._vec = np.empty(3 * n)
        self._dist = np.empty(n)
        self._geomid = np.empty(n, dtype=np.int32)
        self._normal = np.empty(3 * n) if normals else None
        self._gid1 = np.empty(1, dtype=np.int32)
        self._nrm1 = np.empty(3)

    def cast(self, model: mujoco.MjModel, data: mujoco.MjData):
        """Return (dist [m] (n,), geom id (n,), unit normals (n,3) or None, world ray directions (n,3),
        origin (3,)).

        dist is -1 and geom id -1 where nothing is hit within ``cutoff``; normals are None when the caster
        was made with ``normals=False``.
        """
        rot = data.site_xmat[self.site_id].reshape(3, 3)
        origin = data.site_xpos[self.site_id].copy()
        dirs = self.local_dirs @ rot.T
        self._vec.reshape(self.n, 3)[:] = dirs
        mujoco.mj_multiRay(
            model, data, origin, self._vec, self.geomgroup, 1, self.exclude_body,
            self._geomid, self._dist, self._normal, self.n, self.cutoff,
        )  # fmt: skip
        dist, gid = self._dist.copy(), self._geomid.copy()
        normal = None if self._normal is None else self._normal.reshape(self.n, 3).copy()
        hit_robot = np.flatnonzero((gid >= 0) & self.robot_geom[np.maximum(gid, 0)])
        for i in hit_robot:
            travelled, g = float(dist[i]), int(gid[i])
            dist[i], gid[i] = -1.0, -1
            for _ in range(self.MAX_PASSES):
                start = origin + (travelled + 1e-6) * dirs[i]
                d = mujoco.mj_ray(
                    model, data, start, dirs[i], self.geomgroup, 1, int(model.geom_bodyid[g]),
                    self._gid1, self._nrm1,
                )  # fmt: skip
                if d < 0 or self._gid1[0] < 0:
                    break
                travelled += 1e-6 + d
                g = int(self._gid1[0])
                if not self.robot_geom[g]:
                    dist[i], gid[i] = travelled, g
                    if normal is not None:
                        normal[i] = self._nrm1
                    break
        over = (gid < 0) | (dist < 0) | (dist > self.cutoff)
        dist[over], gid[over] = -1.0, -1
        return dist, gid, normal, dirs, origin


def noisy_ranges(
    dist: np.ndarray,
    range_min: float,
    range_max: float,
    noise_std: float,
    dropout_prob: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Measured ranges [m] float32: true distance + N(0, σ²); NaN for no return, out of range or dropout."""
    r = dist + noise_std * rng.standard_normal(dist.shape)
    bad = (dist < 0) | (dist < range_min) | (dist > range_max) | (rng.random(dist.shape) < dropout_prob)
    r[bad] = np.nan
    return r.astype(np.float32)


class LidarSensor:
    """2D horizontal LiDAR from a :class:`LidarConfig`, reading site ``spr/lidar``; readings: LaserScan."""

    field = "lidar"

    def __init__(
        self, model: mujoco.MjModel, cfg: LidarConfig, rng: np.random.Generator, site: str = "spr/lidar"
    ):
        self.cfg = cfg
        self.name = "lidar"
        self.period = 1.0 / cfg.rate_hz
        self.rng = rng
        self.mount = cfg.mount.to_mount()
        self.angle_min, self.angle_increment, n = beam_angles(cfg.fov_deg, cfg.resolution_deg)
        self.caster = PlanarRayCaster(
            model,
            site,
            self.angle_min,
            self.angle_increment,
            n,
            cfg.range_max,
            ignore_geom=marking_geoms(model),
            normals=False,
        )

    def sample(self, model: mujoco.MjModel, data: mujoco.MjData, stamp: float) -> LaserScan:
        dist, _, _, _, _ = self.caster.cast(model, data)
        c = self.cfg
        ranges = noisy_ranges(dist, c.range_min, c.range_max, c.range_noise_std, c.dropout_prob, self.rng)
        return LaserScan(
            stamp=stamp,
            frame="lidar",
            angle_min=self.angle_min,
            angle_increment=self.angle_increment,
            ranges=ranges,
            range_min=c.range_min,
            range_max=c.range_max,
            mount=self.mount,
        )

    def close(self) -> None:
        pass
