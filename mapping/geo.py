"""Geo-referencing: local ENU metres <-> WGS84 lon/lat (docs/architecture.md, Frames).

Local metres relate to lon/lat by the azimuthal equidistant projection centred at the scenario's
origin (``+proj=aeqd +lat_0=<lat> +lon_0=<lon> +datum=WGS84 +units=m``), x east, y north.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pyproj import CRS, Transformer


@dataclass(frozen=True)
class LocalProjection:
    """ENU <-> WGS84 around ``(lat0, lon0)`` [deg]. ``to_lonlat``/``to_local`` are an inverse pair."""

    lat0: float
    lon0: float
    _fwd: Transformer = field(init=False, repr=False, compare=False)
    _inv: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat0 <= 90.0 and -180.0 <= self.lon0 <= 180.0):
            raise ValueError(f"origin lat={self.lat0}, lon={self.lon0} is not a WGS84 coordinate")
        object.__setattr__(self, "lat0", float(self.lat0))
        object.__setattr__(self, "lon0", float(self.lon0))
        local = CRS.from_proj4(f"+proj=aeqd +lat_0={self.lat0!r} +lon_0={self.lon0!r} +datum=WGS84 +units=m")
        object.__setattr__(self, "_fwd", Transformer.from_crs(local, "EPSG:4326", always_xy=True))
        object.__setattr__(self, "_inv", Transformer.from_crs("EPSG:4326", local, always_xy=True))

    def to_lonlat(self, xy) -> np.ndarray:
        """(N,2) local x east, y north [m] -> (N,2) lon, lat [deg]."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        lon, lat = self._fwd.transform(xy[:, 0], xy[:, 1])
        return np.column_stack((lon, lat))

    def to_local(self, lonlat) -> np.ndarray:
        """(N,2) lon, lat [deg] -> (N,2) local x east, y north [m]."""
        ll = np.asarray(lonlat, dtype=float).reshape(-1, 2)
        x, y = self._inv.transform(ll[:, 0], ll[:, 1])
        return np.column_stack((x, y))
