"""Timelines: one lot patrolled several times a day while vehicles come and go (Wanayuth et al.).

A scenario's ``[timeline]`` table says when the patrols happen (times of day; the sun follows them) and
how vehicles change between patrols: drawn at random with per-hour rates, or listed explicitly per spot
(``[[timeline.events]]``). :func:`build_timeline` turns it into one :class:`sim.world.lot.Lot` per patrol —
the same markings, statics and spots, different vehicles — plus the ground-truth state of every spot at
every patrol: ``empty``, ``occupied`` (a vehicle that was not there at the patrol before) or
``continuing`` (the same vehicle as the patrol before). A replacement is a *new* vehicle even when it is
the same model (``same_model``): then only its placement tells it apart, shifted by
``replace_shift`` [m] from the old one's.

Sun position (:func:`sun_position`): the usual low-precision formula — solar declination
δ = −23.44° · cos(2π (N + 10) / 365) for day of year N; hour angle h = 15° · (t − 12 h) with the clock
time t taken as local solar time; elevation e from sin e = sin φ sin δ + cos φ cos δ cos h at the origin
latitude φ; azimuth from north, clockwise, A = 180° + atan2(sin h, cos h sin φ − tan δ cos φ). It is
accurate to about a degree, plenty for shadows. The renderer needs light from above: elevations below
``min_sun_elevation_deg`` (dusk, night) are rendered at that elevation.

Validation (:func:`build_timeline`, before anything runs): patrol times not strictly increasing, a count
of times that disagrees with ``patrol.patrols``, an event naming a spot the lot does not have, a vehicle
that is not in that spot at that time, or an event that cannot apply (arrival in an occupied spot,
departure from an empty one) → one-line :class:`robot.config.ConfigError`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field

from mapping.history import HistoryConfig
from perception.geometry import box_corners
from robot.config import ConfigError, Strict
from sim.world.lot import (
    VEHICLE_SIZES,
    Lot,
    Vehicle,
    VehicleClass,
    lot_route,
    park_vehicle,
    vehicle_looks,
)

STATES = ("empty", "occupied", "continuing")


class VehicleEvent(Strict):
    """A change in one spot just before patrol ``patrol`` (1 = between the first and second patrol).

    ``arrive``: a vehicle parks in the empty spot (``size_class`` or drawn); ``leave``: the vehicle goes;
    ``replace``: another vehicle takes its place (``same_model``: same class and size, parked a little
    differently; else ``size_class`` or drawn). ``vehicle`` optionally names the vehicle expected in the
    spot (``leave``/``replace``), checked against the timeline.
    """

    patrol: int = Field(ge=1, description="index of the first patrol that sees the change (0-based)")
    spot: str
    action: Literal["arrive", "leave", "replace"]
    vehicle: str | None = None
    size_class: VehicleClass | None = None
    same_model: bool = False


class TimelineConfig(Strict):
    """When the patrols happen and how vehicles change between them; what counts as long-term parking."""

    start_time: str = Field("08:00", description="local time of day (HH:MM) of the first patrol")
    times: tuple[str, ...] | None = Field(
        None, description="explicit HH:MM of every patrol (else start + k·interval)"
    )
    day_of_year: int = Field(172, ge=1, le=366)
    year: int = Field(
        2026, ge=1970, le=2200, description="the year of day_of_year: the date recorded logs are stamped with"
    )
    min_sun_elevation_deg: float = Field(
        8.0, ge=1.0, le=60.0, description="[deg] lower sun is rendered at this elevation"
    )
    random: bool = Field(True, description="draw changes at the rates below (explicit events always apply)")
    leave_per_h: float = Field(0.25, ge=0.0, le=50.0, description="[1/h] departures of a parked vehicle")
    replace_per_h: float = Field(
        0.10, ge=0.0, le=50.0, description="[1/h] departure followed by another arrival"
    )
    arrive_per_h: float = Field(0.30, ge=0.0, le=50.0, description="[1/h] arrivals in an empty spot")
    same_model_share: float = Field(
        0.3, ge=0.0, le=1.0, description="share of replacements by the same model"
    )
    replace_shift: tuple[float, float] = Field(
        (0.15, 0.35), description="[m] same-model replacement: offset range"
    )
    events: tuple[VehicleEvent, ...] = ()
    long_term_patrols: int = Field(
        HistoryConfig.long_term_patrols,
        ge=1,
        description="flag a vehicle seen continuing in this many patrols in a row",
    )
    long_term_s: float | None = Field(
        HistoryConfig.long_term_s,
        gt=0.0,
        description="[s] or parked longer than this (None: patrol count only)",
    )
    same_vehicle_m: float = Field(
        HistoryConfig.same_vehicle_m,
        gt=0.0,
        le=1.0,
        description="[m] mean nearest-point distance: same vehicle below",
    )


@dataclass(frozen=True)
class PatrolPlan:
    """One patrol: its index, time [s since midnight], sun (azimuth from east CCW, elevation) [deg], lot."""

    index: int
    time_s: float
    sun_azimuth_deg: float
    sun_elevation_deg: float
    lot: Lot


@dataclass(frozen=True)
class Timeline:
    """The patrols and, per patrol, which vehicle id occupies each spot (None = empty)."""

    patrols: tuple[PatrolPlan, ...]
    occupants: tuple[dict[str, str | None], ...]
    settings: TimelineConfig

    @property
    def spot_ids(self) -> tuple[str, ...]:
        return tuple(s.id for s in self.patrols[0].lot.spots)

    def states(self) -> dict[str, list[str]]:
        """Ground truth: spot id → one state per patrol."""
        return gt_states(self.occupants)


def gt_states(occupants: tuple[dict[str, str | None], ...] | list) -> dict[str, list[str]]:
    """Spot id → states per patrol from the occupant ids per patrol (None = empty)."""
    out: dict[str, list[str]] = {}
    for sid in occupants[0]:
        row = []
        for k, occ in enumerate(occupants):
            v = occ.get(sid)
            if v is None:
                row.append("empty")
            elif k > 0 and occupants[k - 1].get(sid) == v:
                row.append("continuing")
            else:
                row.append("occupied")
        out[sid] = row
    return out


# ------------------------------------------------------------------------------------------ sun
def parse_clock(text: str, field: str = "timeline.start_time") -> float:
    """'HH:MM' (or 'HH:MM:SS') → seconds since midnight; ConfigError naming ``field`` otherwise."""
    try:
        parts = [int(x) for x in text.split(":")]
        if not 2 <= len(parts) <= 3:
            raise ValueError
        h, m, s = (parts + [0])[:3]
        if not (0 <= h < 24 and 0 <= m < 60 and 0 <= s < 60):
            raise ValueError
    except ValueError:
        raise ConfigError(f"{field}: {text!r} is not a time of day HH:MM") from None
    return float(h * 3600 + m * 60 + s)


def sun_position(time_s: float, lat_deg: float, day_of_year: int = 172) -> tuple[float, float]:
    """(azimuth from north clockwise, elevation) [deg] of the sun at local solar time ``time_s`` [s]."""
    phi = math.radians(lat_deg)
    dec = math.radians(-23.44) * math.cos(2 * math.pi * (day_of_year + 10) / 365.0)
    h = math.radians(15.0 * ((time_s % 86400.0) / 3600.0 - 12.0))
    sin_e = math.sin(phi) * math.sin(dec) + math.cos(phi) * math.cos(dec) * math.cos(h)
    el = math.degrees(math.asin(max(-1.0, min(1.0, sin_e))))
    az = (
        math.degrees(math.atan2(math.sin(h), math.cos(h) * math.sin(phi) - math.tan(dec) * math.cos(phi)))
        + 180.0
    )
    return az % 360.0, el


def render_sun(time_s: float, lat_deg: float, settings: TimelineConfig) -> tuple[float, float]:
    """(azimuth from east CCW, elevation) [deg] as ``sim.world.appearance`` takes them; low sun clamped."""
    az_north_cw, el = sun_position(time_s, lat_deg, settings.day_of_year)
    return (90.0 - az_north_cw) % 360.0, max(el, settings.min_sun_elevation_deg)


def patrol_times(settings: TimelineConfig, patrols: int, interval_s: float) -> list[float]:
    """[s since midnight of the first day] per patrol; strictly increasing or ConfigError."""
    if settings.times is not None:
        if len(settings.times) != patrols:
            raise ConfigError(f"timeline.times: {len(settings.times)} times for patrol.patrols = {patrols}")
        t = [parse_clock(x, f"timeline.times[{i}]") for i, x in enumerate(settings.times)]
        for i in range(1, len(t)):
            if t[i] <= t[i - 1]:
                raise ConfigError(
                    f"timeline.times: patrol {i} at {settings.times[i]} is not after {settings.times[i - 1]}"
                )
        return t
    if patrols > 1 and interval_s <= 0:
        raise ConfigError(f"patrol.interval_s: {interval_s} must be > 0 for {patrols} patrols")
    t0 = parse_clock(settings.start_time)
    return [t0 + k * interval_s for k in range(patrols)]


# ------------------------------------------------------------------------------------------ vehicles
def _new_vehicle(
    vid: str, spot_id: str, cls: str, c, yaw: float, rng: np.random.Generator, plates
) -> Vehicle:
    vl, vw, vh, _ = VEHICLE_SIZES[cls]
    colour, plate = vehicle_looks(rng)
    return Vehicle(vid, spot_id, np.asarray(c, float), float(yaw), vl, vw, vh, cls, plate, colour, plates)


def _park(lot: Lot, spot, cls: str | None, avoid: list, rng: np.random.Generator):
    p = lot.params if cls is None else lot.params.model_copy(update={"vehicle_classes": (cls,)})
    cls, c, yaw, _poly = park_vehicle(p, spot, avoid, rng)
    return cls, c, yaw


def _repark(old: Vehicle, spot, shift: tuple[float, float], avoid: list, rng: np.random.Generator):
    """Same model, parked ``shift`` [m] away (across the stall, or along it when that does not fit)."""
    from shapely.geometry import Polygon

    a = spot.axis
    n = np.array([-a[1], a[0]])
    for _ in range(20):
        d = float(rng.uniform(*shift))
        direction = n if rng.random() < 0.5 else -n
        if rng.random() < 0.3:
            direction = a if rng.random() < 0.5 else -a
        c = old.center + d * direction
        yaw = old.yaw + float(rng.normal(0.0, math.radians(1.5)))
        poly = Polygon(box_corners(c, yaw, old.length, old.width))
        if all(poly.distance(q) >= 0.05 for q in avoid) and Polygon(spot.polygon).buffer(0.6).contains(poly):
            return c, yaw
    return None


def build_timeline(
    lot: Lot,
    settings: TimelineConfig,
    patrols: int,
    interval_s: float,
    lat_deg: float,
    rng: np.random.Generator,
    keep_route: bool = False,
) -> Timeline:
    """Per patrol a lot (``lot``'s vehicles at patrol 0) and the occupant ids; ConfigError on bad input.

    ``keep_route``: every patrol drives ``lot``'s route (imported layouts); else the route is re-planned
    around each patrol's vehicles.
    """
    from shapely.geometry import Polygon

    times = patrol_times(settings, patrols, interval_s)
    spots = {s.id: s for s in lot.spots}
    events: dict[tuple[int, str], VehicleEvent] = {}
    for i, e in enumerate(settings.events):
        where = f"timeline.events[{i}]"
        if e.spot not in spots:
            raise ConfigError(f"{where}.spot: {e.spot!r} is not a spot of the lot")
        if e.patrol >= patrols:
            raise ConfigError(
                f"{where}.patrol: {e.patrol} but there are only {patrols} patrols (0..{patrols - 1})"
            )
        if (e.patrol, e.spot) in events:
            raise ConfigError(f"{where}: a second event for spot {e.spot} before patrol {e.patrol}")
        events[(e.patrol, e.spot)] = e
    obstacles = [Polygon(s.footprint) for s in lot.statics if s.kind in ("curb", "island", "pole", "tree")]
    current: dict[str, Vehicle] = {v.spot_id: v for v in lot.vehicles if v.spot_id is not None}
    unassigned = [v for v in lot.vehicles if v.spot_id is None]
    known = {v.id for v in lot.vehicles}
    counter = len(lot.vehicles)
    plates = ("front", "back") if lot.params.plates == "both" else (lot.params.plates,)
    plans = [PatrolPlan(0, times[0], *render_sun(times[0], lat_deg, settings), lot)]
    occupants = [{sid: (current[sid].id if sid in current else None) for sid in spots}]
    for k in range(1, patrols):
        dt_h = (times[k] - times[k - 1]) / 3600.0
        # competing exponential clocks: a parked vehicle goes (left or replaced) with 1 - exp(-(l + r) dt)
        out_rate = settings.leave_per_h + settings.replace_per_h
        p_go = 1.0 - math.exp(-out_rate * dt_h)
        p_leave = p_go * settings.leave_per_h / out_rate if out_rate > 0 else 0.0
        p_repl = p_go - p_leave
        p_arr = 1.0 - math.exp(-settings.arrive_per_h * dt_h)
        for sid, spot in spots.items():
            ev = events.get((k, sid))
            old = current.get(sid)
            if ev is not None:
                where = f"timeline.events[{settings.events.index(ev)}]"
                if ev.vehicle is not None and ev.vehicle not in known:
                    raise ConfigError(f"{where}.vehicle: {ev.vehicle!r} does not exist in the timeline")
                if ev.action == "arrive" and old is not None:
                    raise ConfigError(
                        f"{where}: spot {sid} is occupied by {old.id} before patrol {k}; cannot arrive"
                    )
                if ev.action in ("leave", "replace"):
                    if old is None:
                        raise ConfigError(
                            f"{where}: spot {sid} is empty before patrol {k}; nothing to {ev.action}"
                        )
                    if ev.vehicle is not None and ev.vehicle != old.id:
                        raise ConfigError(
                            f"{where}.vehicle: {ev.vehicle!r} is not in spot {sid} "
                            f"before patrol {k} ({old.id} is)"
                        )
                action, cls, same = ev.action, ev.size_class, ev.same_model
            elif settings.random:
                u = rng.random()
                if old is None:
                    action = "arrive" if u < p_arr else None
                else:
                    action = "leave" if u < p_leave else ("replace" if u < p_leave + p_repl else None)
                cls, same = None, bool(rng.random() < settings.same_model_share)
            else:
                action = None
            if action is None:
                continue
            others = [Polygon(v.footprint()) for s2, v in current.items() if s2 != sid] + obstacles
            if action == "leave":
                del current[sid]
                continue
            placed = None
            if action == "replace" and same:
                pose = _repark(old, spot, settings.replace_shift, others, rng)
                if pose is not None:
                    placed = (old.size_class, *pose)
            if placed is None:
                placed = _park(lot, spot, cls, others, rng)
            counter += 1
            vid = f"V{counter:03d}"
            known.add(vid)
            current[sid] = _new_vehicle(vid, sid, placed[0], placed[1], placed[2], rng, plates)
        vehicles = tuple(sorted(current.values(), key=lambda v: v.id)) + tuple(unassigned)
        if keep_route:
            route, start = lot.route, lot.start
        else:
            route, start = lot_route(
                lot.params, list(lot.spots), list(vehicles), list(lot.statics), lot.bounds
            )
        lot_k = dataclasses.replace(lot, vehicles=vehicles, route=route, start=start)
        plans.append(PatrolPlan(k, times[k], *render_sun(times[k], lat_deg, settings), lot_k))
        occupants.append({sid: (current[sid].id if sid in current else None) for sid in spots})
    return Timeline(tuple(plans), tuple(occupants), settings)


def format_clock(time_s: float) -> str:
    """Seconds since midnight of the first day → 'HH:MM' (with '+Nd' on later days)."""
    d, rem = divmod(int(round(time_s)), 86400)
    text = f"{rem // 3600:02d}:{rem % 3600 // 60:02d}"
    return text + (f"+{d}d" if d else "")
