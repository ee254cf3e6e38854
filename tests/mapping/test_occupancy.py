import numpy as np
import pytest

from mapping.occupancy import OccupancyConfig, Vehicle, VehicleTracker, fuse, occupancy, overlap_fractions
from perception.geometry import Pose2, wrap_angle
from perception.types import Footprint

W, L = 2.7, 5.5


def _row_spots(n, y0=0.0, facing=1):
    return [
        np.array([[k * W, y0], [(k + 1) * W, y0], [(k + 1) * W, y0 + facing * L], [k * W, y0 + facing * L]])
        for k in range(n)
    ]


def _scene(rng):
    spots = _row_spots(8) + _row_spots(8, 0.0, -1)
    occupied = rng.random(len(spots)) < 0.6
    cars = []
    for s, occ in zip(spots, occupied):
        if occ:
            c = s.mean(axis=0) + rng.normal(0, 0.1, 2)
            cars.append((c, rng.uniform(4.0, 5.2), rng.uniform(1.7, 2.0), np.pi / 2 + rng.normal(0, 0.03)))
    return spots, occupied, cars


def _observe(cars, rng, poses, sigma=0.15):
    """Noisy footprints in base_link from each pose, cars within 12 m; a few spurious ones."""
    frames = []
    for pose in poses:
        fps = []
        for c, length, width, yaw in cars:
            if np.hypot(*(c - (pose.x, pose.y))) > 12.0:
                continue
            cb = pose.inverse_transform_points(c + rng.normal(0, sigma, 2))[0]
            y = yaw - pose.yaw + rng.normal(0, 0.05) + (np.pi if rng.random() < 0.3 else 0.0)
            fps.append(
                Footprint(
                    tuple(cb),
                    length + rng.normal(0, 0.2),
                    width + rng.normal(0, 0.1),
                    float(wrap_angle(y)),
                    confidence=float(rng.uniform(0.6, 0.95)),
                )
            )
        if rng.random() < 0.2:  # a one-off false detection
            fps.append(Footprint(tuple(rng.uniform(-20, 20, 2)), 4.0, 1.8, 0.0, confidence=0.5))
        frames.append((pose, fps))
    return frames


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tracker_recovers_vehicles_and_occupancy_from_noisy_footprints(seed):
    rng = np.random.default_rng(seed)
    spots, occupied, cars = _scene(rng)
    poses = [
        Pose2(x, 8.0 * side, 0.0 if side > 0 else np.pi) for side in (1, -1) for x in np.arange(-5, 27, 1.0)
    ]
    tr = VehicleTracker(OccupancyConfig(eps=0.8, min_samples=3))
    for pose, fps in _observe(cars, rng, poses):
        tr.add(fps, pose)
    vehicles = tr.vehicles()
    assert len(vehicles) == len(cars)
    for c, length, _width, yaw in cars:
        v = min(vehicles, key=lambda v: np.hypot(*(np.asarray(v.center) - c)))
        assert np.hypot(*(np.asarray(v.center) - c)) < 0.15
        assert abs(wrap_angle(2 * (v.yaw - yaw))) / 2 < np.radians(5)
        assert abs(v.length - length) < 0.3 and v.width <= v.length
        assert v.detections >= 3 and 0.9 < v.confidence <= 1.0
    occ = occupancy(spots, vehicles, 0.25)
    assert [o for o, _ in occ] == occupied.tolist()
    assert all(0.5 <= c <= 1.0 for _, c in occ)


def test_overlap_threshold_and_confidence():
    spot = np.array([[0, 0], [W, 0], [W, L], [0, L]], float)
    # a car sitting over the line: 0.6 m of its 1.8 m width inside the spot, over 4 m of length
    v = Vehicle((W + 0.3, L / 2), 4.0, 1.8, np.pi / 2, 10, 0.9)
    ((f, k),) = overlap_fractions([spot], [v])
    assert f == pytest.approx(0.6 * 4.0 / (W * L)) and k == 0
    assert occupancy([spot], [v], 0.25) == [(False, pytest.approx(0.5 + 0.5 * min(1, (0.25 - f) / 0.2)))]
    assert occupancy([spot], [v], 0.1)[0][0] is True
    inside = Vehicle((W / 2, L / 2), 4.5, 1.8, np.pi / 2, 10, 1.0)
    ((occ, conf),) = occupancy([spot], [inside], 0.25)
    assert occ and conf == pytest.approx(1.0)
    assert occupancy([spot], [], 0.25) == [(False, 1.0)]


def test_fuse_handles_heading_ambiguity_and_swapped_sides():
    rows = np.array(
        [
            [0, 0, 4.5, 1.8, 0.5, 1.0],
            [0.1, 0, 4.4, 1.8, 0.5 + np.pi, 1.0],
            [0, 0.1, 1.8, 4.6, 0.5 + np.pi / 2, 1.0],
        ]
    )
    v = fuse(rows)
    assert v.length == pytest.approx(4.5) and v.width == pytest.approx(1.8)
    assert abs(wrap_angle(2 * (v.yaw - 0.5))) < 1e-6
    assert v.detections == 3


def test_dbscan_keeps_adjacent_cars_apart_and_drops_noise():
    tr = VehicleTracker(OccupancyConfig(eps=0.8, min_samples=3))
    rng = np.random.default_rng(5)
    for _ in range(10):
        tr.add(
            [
                Footprint((x + rng.normal(0, 0.2), rng.normal(0, 0.2)), 4.5, 1.8, np.pi / 2, frame="map")
                for x in (0.0, W, 2 * W)
            ],
            Pose2(),
        )
    tr.add([Footprint((30.0, 30.0), 4.5, 1.8, 0.0, frame="map")], Pose2())  # seen once: noise
    assert len(tr) == 31
    assert len(tr.vehicles()) == 3
    with pytest.raises(ValueError):
        tr.add([Footprint((0, 0), 1, 1, 0, frame="lidar")], Pose2())


def test_fragments_inside_a_better_seen_car_are_dropped():
    """A car seen whole from many views and, from a few, only its front half (a separate DBSCAN cluster
    1.3 m ahead): one vehicle. Two cars side by side stay two; overlap 1 (and no overlap suppression)
    keeps the fragment."""
    rng = np.random.default_rng(7)

    def track(overlap):
        cfg = OccupancyConfig(eps=0.5, min_samples=3, fragment_overlap=overlap, max_overlap=overlap)
        tr = VehicleTracker(cfg)
        for _ in range(12):  # the whole car at (0, 0), along y; its neighbour a stall width away
            tr.add(
                [
                    Footprint(
                        (x + rng.normal(0, 0.05), rng.normal(0, 0.05)), 4.6, 1.8, np.pi / 2, frame="map"
                    )
                    for x in (0.0, W)
                ],
                Pose2(),
            )
        for _ in range(5):  # the front half alone
            tr.add(
                [Footprint((rng.normal(0, 0.05), 1.3 + rng.normal(0, 0.05)), 1.9, 1.7, 0.0, frame="map")],
                Pose2(),
            )
        return tr.vehicles()

    kept = track(0.5)
    assert len(kept) == 2 and all(v.length > 4.0 for v in kept)
    assert len(track(1.0)) == 3
    with_fragment = track(1.0)
    small = min(with_fragment, key=lambda v: v.length * v.width)
    assert small.detections == 5 and small.length < 2.5


def _box(cx, cy, yaw, length=4.6, width=1.8, detections=10, confidence=0.9):
    from mapping.occupancy import Vehicle

    return Vehicle((cx, cy), length, width, yaw, detections, confidence)


def test_one_car_one_box_and_no_car_narrower_than_a_car():
    from mapping.occupancy import OccupancyConfig, VehicleTracker, suppress_overlaps

    car = _box(0.0, 0.0, 0.0, detections=40)
    crosswise = _box(0.5, 0.0, np.pi / 2, 4.6, 1.9, detections=8)  # the same car completed along its width
    neighbour = _box(0.0, 2.6, 0.0, detections=5)  # the next stall: touches nothing
    kept = suppress_overlaps([crosswise, car, neighbour])
    assert kept == [car, neighbour]
    assert suppress_overlaps([crosswise, car], max_overlap=1.0) == [crosswise, car]
    # a wall seen edge-on, fused from many views, is narrower than any car
    tr = VehicleTracker(OccupancyConfig(eps=0.5, min_samples=3))
    wall = [Footprint((x, 5.0), 6.0, 0.3, 0.0, 0.9, "map") for x in np.linspace(10.0, 10.2, 8)]
    real = [Footprint((x, -5.0), 4.5, 1.8, 0.0, 0.9, "map") for x in np.linspace(0.0, 0.2, 8)]
    tr.add(wall + real, Pose2())
    assert [round(v.center[1]) for v in tr.vehicles()] == [-5]
    # ... but it hides the paint behind it all the same: the occluders keep every fused box
    assert [round(v.center[1]) for v in tr.boxes()] == [-5, 5]
    tr.add([Footprint((0.1, -5.0), 4.5, 1.8, 0.0, 0.9, "map")], Pose2())  # a new view empties both caches
    assert len(tr.boxes()) == 2 and len(tr.vehicles()) == 1 and tr.vehicles()[0].detections == 9


def test_a_few_views_touching_a_well_seen_car_are_a_piece_of_it():
    from mapping.occupancy import suppress_overlaps

    car = _box(0.0, 0.0, 0.0, detections=50)
    bonnet = _box(2.9, 0.3, 0.0, 1.9, 0.9, detections=4)  # beyond the car's fused box, touching it
    neighbour = _box(0.0, 2.6, 0.0, detections=6)  # the next stall, seen less: touches nothing
    twin = _box(4.55, 0.0, 0.0, detections=30)  # nose to tail, touching: seen about as often, a car
    assert suppress_overlaps([car, bonnet, neighbour, twin], piece_support=0.2) == [car, neighbour, twin]
    assert suppress_overlaps([car, bonnet], max_overlap=1.0) == [car, bonnet]
    seen_more = _box(2.9, 0.3, 0.0, 1.9, 0.9, detections=11)  # more than a fifth of the car's views
    assert suppress_overlaps([car, seen_more], max_overlap=1.0, piece_support=0.2) == [car, seen_more]
    # in the tracker: the piece's few footprints make a box of their own, which the car map leaves out
    tr = VehicleTracker(OccupancyConfig(eps=0.5, min_samples=3))
    whole = [Footprint((x, 0.0), 4.5, 1.8, 0.0, 0.9, "map") for x in np.linspace(0.0, 0.2, 40)]
    piece = [Footprint((x, 0.2), 1.6, 1.0, 0.0, 0.9, "map") for x in np.linspace(3.0, 3.1, 4)]
    tr.add(whole + piece, Pose2())
    assert len(tr.boxes()) == 2 and [v.detections for v in tr.vehicles()] == [40]
    with pytest.raises(ValueError, match="piece_support"):
        OccupancyConfig(piece_support=1.0)


def test_two_cars_side_by_side_chained_into_one_cluster_are_two_boxes():
    from mapping.occupancy import split_side_by_side

    rng = np.random.default_rng(3)
    # two cars 2.2 m apart across (tight stalls); complete views centre on each car, and partial views
    # of their facing flanks put centres in the gap, which chains the two into one DBSCAN cluster
    cars = [
        Footprint((rng.normal(0, 0.05), y + rng.normal(0, 0.05)), 4.5, 1.8, 0.0, 0.9, "map")
        for y in (0.0, 2.2)
        for _ in range(30)
    ]
    flanks = [Footprint((rng.normal(0, 0.2), y), 4.5, 1.0, 0.0, 0.9, "map") for y in np.linspace(0.5, 1.7, 8)]
    tr = VehicleTracker(OccupancyConfig(eps=0.8, min_samples=3))
    tr.add(cars + flanks, Pose2())
    got = sorted(round(v.center[1], 1) for v in tr.vehicles())
    assert len(got) == 2 and abs(got[0] - 0.1) <= 0.2 and abs(got[1] - 2.1) <= 0.2
    whole = VehicleTracker(OccupancyConfig(eps=0.8, min_samples=3, split_gap=0.0))
    whole.add(cars + flanks, Pose2())
    assert len(whole.vehicles()) == 1  # the failure the split mends
    # one car's views, complete and partial (nose, tail, a flank): one car, not split
    one = np.array([[rng.normal(0, 0.3), rng.normal(0, 0.25), 4.5, 1.8, 0.0, 0.9] for _ in range(60)])
    assert len(split_side_by_side(one, 1.5)) == 1
    assert (
        len(
            split_side_by_side(
                np.asarray([[f.center[0], f.center[1], 4.5, 1.8, 0.0, 0.9] for f in cars]), 0.0
            )
        )
        == 1
    )


def test_structure_in_the_lidar_map_is_not_a_vehicle():
    from mapping.occupancy import drop_structure, structure_points

    rng = np.random.default_rng(0)
    # a fence along y = -3 (12 m, points every 5 cm), a building corner, and three cars' faces in a row
    fence = np.column_stack((np.arange(0.0, 12.0, 0.05), np.full(240, -3.0)))
    corner = np.vstack(
        (
            np.column_stack((np.arange(20.0, 30.0, 0.05), np.full(200, 0.0))),
            np.column_stack((np.full(120, 20.0), np.arange(0.0, 6.0, 0.05))),
        )
    )
    faces = np.vstack(
        [
            np.column_stack((np.arange(x, x + 1.8, 0.05), np.full(36, 5.0 + dy)))
            for x, dy in ((0.0, 0.0), (2.6, 0.4), (5.2, -0.3))
        ]
    )
    pts = np.vstack((fence, corner, faces)) + rng.normal(
        0.0, 0.01, (len(fence) + len(corner) + len(faces), 2)
    )
    wall = structure_points(pts)
    assert wall[: len(fence)].all() and wall[len(fence) : len(fence) + len(corner)].all()
    assert not wall[len(fence) + len(corner) :].any()
    cars = [_box(0.9, 5.0 + 2.3, np.pi / 2), _box(6.1, 5.0 - 0.3 + 2.3, np.pi / 2)]
    phantoms = [_box(4.0, -3.5, 0.0), _box(22.0, 0.5, 0.0)]  # a fence and a building face taken for cars
    assert drop_structure(cars + phantoms, pts) == cars
    assert drop_structure(cars + phantoms, np.zeros((0, 2))) == cars + phantoms
