"""Simulated vertical-plane laser range finder, Hokuyo UTM-30LX-like: range AND intensity.

Beams leave the site ``spr/lrf`` in its x–y plane (the default mount turns that plane into the
``base_link`` y–z plane). Intensity [0–1] = reflectivity of the hit surface × cos(incidence)^q ×
range fall-off 1 / (1 + (r / r0)²), plus Gaussian noise. Reflectivity comes from the hit geom's name
(or its nearest named ancestor body) through an ordered ``fnmatch`` pattern table; the first match wins.
"""

from __future__ import annotations

from dataclasses import dataclass
from fnmatch import fnmatchcase

import mujoco
import numpy as np

from robot.config import LrfConfig
from robot.hal import LaserScan
from sim.sensors.lidar import PlanarRayCaster, beam_angles, noisy_ranges

# Diffuse reflectivity at 905 nm, roughly: retro-reflective plate > road paint (glass beads) > concrete
# > asphalt > dark glossy car paint (most light is reflected specularly away from the sensor).
DEFAULT_REFLECTIVITY: tuple[tuple[str, float], ...] = (
    ("vehicle/*/plate*", 0.95),
    ("marking/*", 0.80),
    ("static/ground/*", 0.25),
    ("static/curb/*", 0.45),
    ("static/island/*", 0.35),
    ("static/building/*", 0.50),
    ("static/pole/*", 0.40),
    ("static/fence/*", 0.35),
    ("static/tree/*", 0.30),
    ("vehicle/*", 0.12),
)


@dataclass(frozen=True)
class IntensityModel:
    """Intensity model parameters: ``table`` is checked before :data:`DEFAULT_REFLECTIVITY`.

    range_scale [m]: r0 of the fall-off; incidence_exponent: q of cos(incidence)^q; default: reflectivity
    of surfaces no pattern matches.
    """

    table: tuple[tuple[str, float], ...] = ()
    default: float = 0.30
    range_scale: float = 10.0
    incidence_exponent: float = 1.0

    def reflectivity(self, name: str) -> float | None:
        for pattern, rho in self.table + DEFAULT_REFLECTIVITY:
            if fnmatchcase(name, pattern):
                return rho
        return None


def geom_reflectivity(model: mujoco.MjModel, im: IntensityModel) -> np.ndarray:
    """Reflectivity per geom (ngeom,): from the geom's name, else its nearest named ancestor body's."""
    out = np.full(model.ngeom, im.default)
    for g in range(model.ngeom):
        rho = im.reflectivity(model.geom(g).name) if model.geom(g).name else None
        b = int(model.geom_bodyid[g])
        while rho is None and b > 0:
            name = model.body(b).name
            rho = im.reflectivity(name) if name else None
            b = int(model.body_parentid[b])
        if rho is not None:
            out[g] = rho
    return out


class LrfSensor:
    """Vertical LRF from a :class:`LrfConfig`, reading site ``spr/lrf``; readings: LaserScan with
    intensities."""

    field = "lrf"

    def __init__(
        self,
        model: mujoco.MjModel,
        cfg: LrfConfig,
        rng: np.random.Generator,
        intensity: IntensityModel = IntensityModel(),
        site: str = "spr/lrf",
    ):
        self.cfg = cfg
        self.name = "lrf"
        self.period = 1.0 / cfg.rate_hz
        self.rng = rng
        self.intensity = intensity
        self.mount = cfg.mount.to_mount()
        self.angle_min, self.angle_increment, n = beam_angles(cfg.fov_deg, cfg.resolution_deg)
        self.caster = PlanarRayCaster(model, site, self.angle_min, self.angle_increment, n, cfg.range_max)
        self.rho = geom_reflectivity(model, intensity)

    def true_intensity(
        self, dist: np.ndarray, gid: np.ndarray, normal: np.ndarray, dirs: np.ndarray
    ) -> np.ndarray:
        """Noise-free intensity [0–1] per beam (0 where nothing is hit)."""
        hit = gid >= 0
        cos_inc = np.abs(np.einsum("ij,ij->i", normal, dirs))
        rho = self.rho[np.maximum(gid, 0)]
        im = self.intensity
        val = rho * cos_inc**im.incidence_exponent / (1.0 + (np.maximum(dist, 0.0) / im.range_scale) ** 2)
        return np.where(hit, val, 0.0)

    def sample(self, model: mujoco.MjModel, data: mujoco.MjData, stamp: float) -> LaserScan:
        dist, gid, normal, dirs, _ = self.caster.cast(model, data)
        c = self.cfg
        ranges = noisy_ranges(dist, c.range_min, c.range_max, c.range_noise_std, c.dropout_prob, self.rng)
        inten = self.true_intensity(
            dist, gid, normal, dirs
        ) + c.intensity_noise_std * self.rng.standard_normal(len(dist))
        inten = np.clip(inten, 0.0, 1.0)
        inten[np.isnan(ranges)] = 0.0
        return LaserScan(
            stamp=stamp,
            frame="lrf",
            angle_min=self.angle_min,
            angle_increment=self.angle_increment,
            ranges=ranges,
            range_min=c.range_min,
            range_max=c.range_max,
            mount=self.mount,
            intensities=inten.astype(np.float32),
        )

    def close(self) -> None:
        pass
