"""The whole camera pipeline on ray-cast synthetic lots: lines recovered in base_link, slots, timing."""

import cv2
import numpy as np
import pytest

from perception.camera import ground_depth_map, project_points
from perception.geometry import CameraIntrinsics, Mount
from perception.pipeline import PerceptionResult, Pipeline, PipelineConfig
from perception.segmentation import ClassicalSegmenter
from perception.types import Footprint, SegClass
from tests.perception.synthetic_scene import YELLOW, default_lot, render

INTR = CameraIntrinsics.from_fov(640, 480, 90.0)
LEVEL = Mount(0.95, 0.0, 1.0, 0.0, np.radians(30.0), 0.0)
TILTED = Mount(0.95, 0.05, 1.02, np.radians(2.0), np.radians(27.0), np.radians(-3.0))


def visible_part(p0, p1, intr, mount, max_range=8.0):
    """Sub-segment of a GT line (x, y) [m] that the camera sees within max_range of its ground point."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    t = np.linspace(0.0, 1.0, 400)
    pts = p0 + t[:, None] * (p1 - p0)
    uv = project_points(np.column_stack((pts, np.zeros(len(pts)))), intr, mount)
    ok = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 2) & (uv[:, 0] <= intr.width - 3) & (uv[:, 1] >= 2)
    ok &= (uv[:, 1] <= intr.height - 3) & (np.hypot(pts[:, 0] - mount.x, pts[:, 1] - mount.y) <= max_range)
    if not ok.any():
        return None
    return pts[ok][0], pts[ok][-1], bool(ok[0]), bool(ok[-1])


def recovered(gt0, gt1, lines, tol=0.15, ang=np.radians(5.0)):
    """The marking rule of docs/architecture.md, Metrics: segments within tol of the GT centre line and within
    ang of its direction cover >= 80 % of it. Returns (covered fraction, the such segment overlapping it
    most)."""
    d = gt1 - gt0
    length = np.hypot(*d)
    u, n = d / length, np.array([-d[1], d[0]]) / length
    cover = np.zeros(200, bool)
    best, best_overlap = None, 0.0
    for s in lines:
        a, b = np.asarray(s.p0), np.asarray(s.p1)
        dang = abs(((s.angle - np.arctan2(d[1], d[0])) + np.pi / 2) % np.pi - np.pi / 2)
        if dang > ang or max(abs((a - gt0) @ n), abs((b - gt0) @ n)) > tol:
            continue
        ta, tb = sorted(((a - gt0) @ u / length, (b - gt0) @ u / length))
        if tb < 0 or ta > 1:
            continue
        cover[int(np.clip(ta, 0, 1) * 199) : int(np.clip(tb, 0, 1) * 199) + 1] = True
        overlap = min(tb, 1) - max(ta, 0)
        if overlap > best_overlap:
            best, best_overlap = s, overlap
    return cover.mean(), best


@pytest.fixture(scope="module", params=[LEVEL, TILTED], ids=["level", "pitch_roll_yaw"])
def run(request):
    mount = request.param
    lot = default_lot()
    rgb, _ = render(INTR, mount, lot, np.random.default_rng(11))
    pipe = Pipeline(PipelineConfig(), ClassicalSegmenter())
    return mount, lot, rgb, pipe, pipe.step(rgb, INTR, mount)


def test_lines_are_recovered_in_base_link(run):
    mount, lot, _, _, res = run
    assert isinstance(res, PerceptionResult)
    errs, n_visible = [], 0
    for ln in lot:
        vis = visible_part(ln.p0, ln.p1, INTR, mount)
        if vis is None or np.hypot(*(vis[1] - vis[0])) < 0.8:
            continue
        n_visible += 1
        frac, seg = recovered(vis[0], vis[1], res.lines)
        assert frac >= 0.8, (ln, frac)
        for end, whole in ((vis[0], vis[2]), (vis[1], vis[3])):
            # a true line end (not where the view cuts the line), within 7 m of the camera
            if whole and np.hypot(end[0] - mount.x, end[1] - mount.y) < 7.0:
                errs.append(min(np.hypot(*(np.asarray(seg.p0) - end)), np.hypot(*(np.asarray(seg.p1) - end))))
    assert n_visible >= 6
    assert len(errs) >= 4 and np.median(errs) <= 0.03, errs
    # nothing but the painted lines (fragments of one line are merged): at most one spurious segment
    assert len(res.lines) <= n_visible + 1
    for s in res.lines:
        assert s.frame == "base_link" and 0.05 <= s.width <= 0.3


def test_paint_colour_from_the_image(run):
    """White and yellow lines (one of each in the cast shadow) come out with their colour."""
    mount, lot, _, _, res = run
    checked = 0
    for ln in lot:
        vis = visible_part(ln.p0, ln.p1, INTR, mount)
        if vis is None or np.hypot(*(vis[1] - vis[0])) < 0.8:
            continue
        _, seg = recovered(vis[0], vis[1], res.lines)
        want = "yellow" if ln.colour == YELLOW else "white"
        assert seg.color == want and (seg.yellow > 0.8 if want == "yellow" else seg.yellow < 0.2), (ln, seg)
        checked += 1
    assert checked >= 6


def test_result_contents_and_timing(run):
    _, _, rgb, _pipe, res = run
    assert res.mask.shape == rgb.shape[:2] and (res.mask == SegClass.MARKING).any()
    assert res.bev.shape == PipelineConfig().bev.shape
    assert res.fragments.ndim == 3 and res.fragments.shape[1:] == (2, 2)
    stages = {
        "segment",
        "vehicles",
        "ground",
        "ipm",
        "filter",
        "hough",
        "cluster",
        "refine",
        "guidelines",
        "total",
    }
    assert stages <= set(res.timing)
    assert all(v >= 0.0 for v in res.timing.values())
    assert res.footprints == () and res.guidelines == ()


def test_same_frame_same_result(run):
    mount, _, rgb, pipe, res = run
    again = pipe.step(rgb, INTR, mount)
    assert again.lines == res.lines


class HalfResolution:
    """A segmenter that answers at half resolution (as a CNN on a downscaled input may)."""

    def segment(self, rgb):
        full = ClassicalSegmenter().segment(rgb)
        return cv2.resize(full, (rgb.shape[1] // 2, rgb.shape[0] // 2), interpolation=cv2.INTER_NEAREST)


def test_mask_at_another_resolution_maps_to_the_same_metres(run):
    mount, _, rgb, _, res = run
    half = Pipeline(PipelineConfig(), HalfResolution()).step(rgb, INTR, mount)
    assert half.mask.shape == (240, 320) and len(half.lines) >= len(res.lines) - 1
    for s in res.lines:
        if s.length < 1.5:
            continue
        mid = (np.asarray(s.p0) + np.asarray(s.p1)) / 2
        best = min(half.lines, key=lambda h: np.hypot(*((np.asarray(h.p0) + np.asarray(h.p1)) / 2 - mid)))
        assert abs(abs(np.cos(best.angle - s.angle)) - 1.0) < 1e-2
        assert np.hypot(*((np.asarray(best.p0) + np.asarray(best.p1)) / 2 - mid)) < 0.3


class FakeVehicles:
    def __init__(self):
        self.calls = []

    def detect(self, mask, intrinsics, mount, depth):
        self.calls.append((mask.shape, intrinsics, mount, depth))
        return [Footprint((5.0, 1.0), 4.5, 1.8, 0.1)]


class FakeGuidelines:
    def detect(self, scan):
        return [("guideline", scan)]


def test_optional_detector_slots_and_bad_input():
    rgb = np.full((480, 640, 3), 90, np.uint8)
    veh, gl = FakeVehicles(), FakeGuidelines()
    pipe = Pipeline(PipelineConfig(), ClassicalSegmenter(), vehicle_detector=veh, guideline_extractor=gl)
    depth = np.ones((480, 640))
    res = pipe.step(rgb, INTR, LEVEL, depth=depth, scan="scan-1")
    assert res.footprints == (Footprint((5.0, 1.0), 4.5, 1.8, 0.1),)
    assert res.guidelines == (("guideline", "scan-1"),)
    assert veh.calls[0][0] == (480, 640) and veh.calls[0][3] is depth
    assert pipe.step(rgb, INTR, LEVEL).guidelines == ()  # no scan, no call
    assert res.lines == ()  # plain asphalt: no lines
    with pytest.raises(ValueError):
        pipe.step(rgb[:240], INTR, LEVEL)


def test_depth_drops_marking_pixels_above_the_ground(run):
    """Marking-class pixels on something raised (the depth is shorter than the ground's) are not mapped;
    those on the ground, or without valid depth, are."""
    from perception.camera import ground_depth_map

    mount, _, rgb, pipe, res = run
    depth = ground_depth_map(INTR, mount).copy()
    depth[~np.isfinite(depth)] = 0.0
    flat = pipe.step(rgb, INTR, mount, depth)
    assert [(s.p0, s.p1) for s in flat.lines] == [(s.p0, s.p1) for s in res.lines]  # a flat lot: no change
    raised = depth * np.float32(0.6)  # everything seen is on a surface well above the ground
    lifted = pipe.step(rgb, INTR, mount, raised)
    assert lifted.lines == () and not lifted.bev.any()
    invalid = pipe.step(rgb, INTR, mount, np.zeros_like(depth))  # no depth readings: nothing is dropped
    assert len(invalid.lines) == len(res.lines)
    off = Pipeline(PipelineConfig(ground_rel=None), ClassicalSegmenter()).step(rgb, INTR, mount, raised)
    assert len(off.lines) == len(res.lines)


def test_invalid_depth_next_to_raised_pixels_counts_as_raised():
    """A kerb top far away: its pixels have no depth (edge / range dropouts) but the kerb face beside
    them is valid and raised; paint-coloured pixels there go, invalid pixels amid ground stay."""
    from perception.camera import ground_depth_map

    pipe = Pipeline(PipelineConfig(), ClassicalSegmenter())
    depth = ground_depth_map(INTR, LEVEL).copy()
    depth[~np.isfinite(depth)] = 0.0
    mask = np.zeros((480, 640), np.uint8)
    mask[302:304, 100:300] = SegClass.MARKING  # kerb top, depth invalid
    mask[300:304, 400:600] = SegClass.MARKING  # paint, depth invalid, ground around
    depth[300:304, :] = 0.0
    depth[304:306, 100:300] *= 0.7  # the kerb face below its top: raised
    out = pipe._on_ground(mask, INTR, LEVEL, depth)
    assert not out[302:304, 100:300].any()
    assert out[300:304, 400:600].all()


def test_ground_seen_under_a_raised_surface_is_dropped():
    """The strip of ground seen under a car's sill (a few px below the body in the image, but farther
    than it) is not mapped; paint just below the body in the image but nearer (in front of the car),
    and paint beyond the car (above it in the image), is."""
    from perception.camera import ground_depth_map

    pipe = Pipeline(PipelineConfig(), ClassicalSegmenter())
    ground = ground_depth_map(INTR, LEVEL).copy()
    ground[~np.isfinite(ground)] = 0.0
    depth = ground.copy()
    depth[300:340, 100:300] = ground[339, 100:300] * 0.8  # a car's face, nearer than the ground beside it
    depth[340:346, 100:300] = ground[339, 100:300] * 1.05  # ground under the car, beyond its face
    depth[300:340, 400:600] = ground[360, 400:600] * 1.1  # a car farther away than the paint below it
    mask = np.zeros((480, 640), np.uint8)
    mask[341:345, 100:300] = SegClass.MARKING  # under the first car
    mask[343:347, 400:600] = SegClass.MARKING  # in front of the second car
    mask[292:296, 100:300] = SegClass.MARKING  # beyond the first car
    out = pipe._on_ground(mask, INTR, LEVEL, depth)
    assert not out[341:345, 100:300].any()
    assert out[343:347, 400:600].all()
    assert out[292:296, 100:300].all()


# ------------------------------------------------------------------------------------------ bird's-eye input
def test_top_down_view_maps_pixels_to_base_link_and_back():
    from perception.camera import BevSpec
    from perception.pipeline import TopDownView

    view = TopDownView(0.02, (160.0, 120.0), np.radians(90.0))  # image up = base_link's left
    uv = np.array([[160.0, 120.0], [160.0, 20.0], [60.0, 120.0], [13.0, 250.5]])
    xy = view.to_base(uv)
    assert np.allclose(xy[0], [0.0, 0.0])
    assert np.allclose(xy[1], [0.0, 2.0])  # 100 px up = 2 m left
    assert np.allclose(xy[2], [-2.0, 0.0])  # 100 px to the image's left = 2 m back
    assert np.allclose(view.from_base(xy), uv)
    spec = BevSpec(x_min=-3.0, x_max=3.0, y_min=-3.0, y_max=3.0, m_per_px=0.01)
    a = view.affine_to_bev(spec)
    cr = uv @ a[:, :2].T + a[:, 2]
    assert np.allclose(spec.bev_to_base(cr[:, ::-1]), xy)
    with pytest.raises(ValueError):
        TopDownView(0.0, (0.0, 0.0))


def test_top_down_image_feeds_the_same_line_stages():
    """A rectified 12 × 8 m bird's-eye image (2 cm/px) of two stall lines beside base_link: the pipeline
    recovers them in base_link without any camera model."""
    from perception.camera import BevSpec
    from perception.pipeline import TopDownView

    view = TopDownView(0.02, (200.0, 300.0))  # base_link at column 200, row 300; up = forward
    img = np.full((600, 400, 3), 80, np.uint8)
    img += np.random.default_rng(0).integers(0, 12, img.shape, dtype=np.uint8)
    gt = [((1.0, 2.0), (5.0, 2.0)), ((1.0, -2.5), (5.5, -2.5))]  # (x, y) [m] in base_link
    for a, b in gt:
        (u0, v0), (u1, v1) = view.from_base(np.array([a, b]))
        cv2.line(img, (int(round(u0)), int(round(v0))), (int(round(u1)), int(round(v1))), (235, 235, 230), 6)
    cfg = PipelineConfig(bev=BevSpec(x_min=-5.0, x_max=6.0, y_min=-4.0, y_max=4.0, m_per_px=0.02))
    res = Pipeline(cfg, ClassicalSegmenter()).step_top_down(img, view)
    assert res.mask.shape == img.shape[:2] and res.footprints == ()
    assert {"segment", "ipm", "filter", "hough", "cluster", "total"} <= set(res.timing)
    for a, b in gt:
        cover, _ = recovered(np.array(a), np.array(b), res.lines)
        assert cover > 0.8, (a, b, res.lines)
    assert len(res.lines) <= 4


def _plain_on_ground(pipe, mask, intr, mount, depth):
    """The depth check written plainly on the whole image."""
    cfg = pipe.config
    marking = cv2.compare(mask, int(SegClass.MARKING), cv2.CMP_EQ)
    limit = ground_depth_map(intr, mount) * np.float32(1.0 - cfg.ground_rel) - np.float32(cfg.ground_abs)
    d = np.asarray(depth, dtype=np.float32)
    off = ((d > 0.0) & (d < limit)).astype(np.uint8)
    invalid = ~((d > 0.0) & np.isfinite(d))
    drop = off.astype(bool) | (invalid & cv2.dilate(off, np.ones((5, 5), np.uint8)).astype(bool))
    raised = np.where(off.astype(bool), d, np.float32(np.inf))
    above = cv2.erode(
        raised, np.ones((9, 1), np.uint8), anchor=(0, 8), borderType=cv2.BORDER_CONSTANT, borderValue=np.inf
    )
    drop |= ~invalid & (above < d - np.float32(cfg.ground_abs))
    marking[drop] = 0
    return marking


def test_depth_check_on_the_markings_bounding_box_is_the_check_on_the_whole_image():
    # marking patches anywhere (also at the image's edges), raised boxes, holes of invalid depth
    rng = np.random.default_rng(4)
    intr = CameraIntrinsics.from_fov(160, 120, 90.0)
    mount = Mount(x=0.9, y=0.0, z=1.0, pitch=np.radians(30.0))
    pipe = Pipeline(PipelineConfig(), ClassicalSegmenter())
    ground = ground_depth_map(intr, mount)
    for _ in range(30):
        mask = np.full((120, 160), SegClass.GROUND, np.uint8)
        depth = np.where(np.isfinite(ground), ground, np.nan).astype(np.float32)
        for _ in range(int(rng.integers(1, 8))):
            r, c = int(rng.integers(-10, 120)), int(rng.integers(-10, 160))
            mask[max(r, 0) : r + int(rng.integers(1, 40)), max(c, 0) : c + int(rng.integers(1, 40))] = (
                SegClass.MARKING
            )
            r, c = int(rng.integers(0, 120)), int(rng.integers(0, 160))
            depth[r : r + int(rng.integers(2, 30)), c : c + int(rng.integers(2, 30))] *= rng.uniform(0.5, 1.0)
            r, c = int(rng.integers(0, 120)), int(rng.integers(0, 160))
            depth[r : r + 3, c : c + 3] = rng.choice([0.0, np.nan])
        out = pipe._on_ground(mask, intr, mount, depth)
        np.testing.assert_array_equal(out, _plain_on_ground(pipe, mask, intr, mount, depth))
