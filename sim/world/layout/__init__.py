"""A lot from a surveyed layout in the shared GeoJSON schema (the format: docs/layout.md), in three steps:
:mod:`.read` parses the file and checks every feature's fields, :mod:`.checks` checks the geometry as a
whole, :mod:`.build` makes the :class:`sim.world.lot.Lot`."""

from sim.world.layout.build import lot_from_geojson, lot_from_layout, spot_params
from sim.world.layout.read import Layout, layout_origin, read_layout

__all__ = ["Layout", "layout_origin", "lot_from_geojson", "lot_from_layout", "read_layout", "spot_params"]
