"""sim.world.timeline: per-patrol lots, ground-truth states, sun from the time of day, validation."""

import numpy as np
import pytest

from robot.config import ConfigError
from sim.world.lot import LotConfig, generate_lot
from sim.world.timeline import TimelineConfig, VehicleEvent, build_timeline, gt_states, sun_position

PARAMS = LotConfig(rows=2, spots_per_row=4, occupied=("A01", "A02", "B01"), buildings=0, lamp_posts=False)


@pytest.fixture(scope="module")
def lot():
    return generate_lot(PARAMS, np.random.default_rng(0))


def explicit(*events, **kw):
    return TimelineConfig(random=False, events=tuple(VehicleEvent(**e) for e in events), **kw)


def test_explicit_arrive_leave_replace(lot):
    s = explicit(
        {"patrol": 1, "spot": "A01", "action": "leave", "vehicle": "V001"},
        {"patrol": 1, "spot": "A03", "action": "arrive", "size_class": "van"},
        {"patrol": 2, "spot": "A02", "action": "replace", "same_model": True},
        {"patrol": 2, "spot": "B01", "action": "replace", "size_class": "pickup"},
    )
    tl = build_timeline(lot, s, 3, 3600.0, 43.0, np.random.default_rng(1))
    st = tl.states()
    assert st["A01"] == ["occupied", "empty", "empty"]
    assert st["A03"] == ["empty", "occupied", "continuing"]
    assert st["A02"] == ["occupied", "continuing", "occupied"]
    assert st["B01"] == ["occupied", "continuing", "occupied"]
    assert st["B04"] == ["empty"] * 3
    lots = [p.lot for p in tl.patrols]
    assert all(p.markings is lot.markings and p.spots is lot.spots and p.statics is lot.statics for p in lots)

    def by_spot(patrol_lot):
        return {v.spot_id: v for v in patrol_lot.vehicles}

    old, new = by_spot(lots[1])["A02"], by_spot(lots[2])["A02"]
    assert new.id != old.id and new.size_class == old.size_class and new.length == old.length
    shift = float(np.linalg.norm(new.center - old.center))
    assert 0.14 <= shift <= 0.36  # the same model, parked a little differently
    assert by_spot(lots[2])["B01"].size_class == "pickup"
    assert by_spot(lots[1])["A03"].size_class == "van"
    # the unchanged vehicle is the very same (pose and id)
    assert by_spot(lots[2])["A03"].id == by_spot(lots[1])["A03"].id


def test_random_timeline_is_deterministic_and_changes(lot):
    s = TimelineConfig(leave_per_h=0.3, arrive_per_h=0.5, replace_per_h=0.2)
    a = build_timeline(lot, s, 4, 3600.0, 43.0, np.random.default_rng(7))
    b = build_timeline(lot, s, 4, 3600.0, 43.0, np.random.default_rng(7))
    assert a.occupants == b.occupants
    flat = [x for row in a.states().values() for x in row]
    assert {"empty", "occupied", "continuing"} <= set(flat)
    # no overlapping vehicles in any patrol
    from shapely.geometry import Polygon

    for p in a.patrols:
        polys = [Polygon(v.footprint()) for v in p.lot.vehicles]
        assert all(polys[i].distance(polys[j]) >= 0.049 for i in range(len(polys)) for j in range(i))


def test_gt_states():
    occ = [{"a": "V1", "b": None}, {"a": "V1", "b": "V2"}, {"a": "V3", "b": None}]
    assert gt_states(occ) == {
        "a": ["occupied", "continuing", "occupied"],
        "b": ["empty", "occupied", "empty"],
    }


def test_sun_follows_time_of_day():
    az, el = sun_position(12 * 3600, 43.47, 172)  # June solstice noon: due south, 90 - 43.47 + 23.44
    assert abs(az - 180.0) < 0.5 and abs(el - 69.97) < 0.3
    az_m, el_m = sun_position(8 * 3600, 43.47, 172)
    assert 60 < az_m < 110 and 20 < el_m < 45  # morning: east, lower
    assert sun_position(0, 43.47, 172)[1] < 0  # midnight: below the horizon
    tl = build_timeline(
        generate_lot(PARAMS, np.random.default_rng(0)),
        TimelineConfig(times=("08:00", "12:00", "18:00"), random=False),
        3,
        0.0,
        43.47,
        np.random.default_rng(0),
    )
    els = [p.sun_elevation_deg for p in tl.patrols]
    assert els[1] > els[0] and els[1] > els[2]


@pytest.mark.parametrize(
    "settings, patrols, message",
    [
        (dict(events=({"patrol": 1, "spot": "Z99", "action": "leave"},)), 3, "Z99"),
        (dict(events=({"patrol": 1, "spot": "A01", "action": "leave", "vehicle": "V042"},)), 3, "V042"),
        (
            dict(events=({"patrol": 1, "spot": "A01", "action": "leave", "vehicle": "V002"},)),
            3,
            "not in spot A01",
        ),
        (dict(events=({"patrol": 1, "spot": "A04", "action": "leave"},)), 3, "empty"),
        (dict(events=({"patrol": 1, "spot": "A01", "action": "arrive"},)), 3, "occupied"),
        (dict(events=({"patrol": 5, "spot": "A01", "action": "leave"},)), 3, "only 3 patrols"),
        (dict(times=("09:00", "08:00", "10:00")), 3, "not after"),
        (dict(times=("09:00", "10:00")), 3, "2 times"),
        (dict(times=("9h",)), 1, "HH:MM"),
    ],
)
def test_validation_errors(lot, settings, patrols, message):
    s = TimelineConfig(random=False, **settings)
    with pytest.raises(ConfigError) as err:
        build_timeline(lot, s, patrols, 3600.0, 43.0, np.random.default_rng(0))
    text = str(err.value)
    assert message in text and "\n" not in text and "timeline." in text
