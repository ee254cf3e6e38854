"""Simulated monocular RGB(-D) camera: pinhole render, radial distortion, gain, noise, depth.

One :class:`mujoco.Renderer` per camera is created once and reused for every frame (RGB, depth and the
ground-truth label image share it). The rendered image is exactly the pinhole image of
``CameraConfig.intrinsics()``: the renderer's frustum is set from the intrinsics on every frame, so the
model camera contributes only its pose (which must follow :func:`mount_to_mujoco_camera`).

With distortion, a pinhole image with a margin (wide enough to cover every distorted pixel) is rendered
and resampled with ``cv2.remap`` (bilinear for RGB, nearest for depth and labels).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import cv2
import mujoco
import numpy as np

from perception.geometry import CameraIntrinsics, Mount
from robot.config import CameraConfig
from robot.hal import CameraImage
from sim.world.robot_model import camera_rotation, mujoco_quat

NEAR_CLIP = 0.05  # [m] largest near-plane distance a camera accepts (see CameraSensor)
_MAX_MARGIN_SCALE = 2.0  # a distorted camera never renders a pinhole image wider than this factor
_LUT_STEP = 0.001  # [m] depth step of the depth-noise look-up tables


def mount_to_mujoco_camera(mount: Mount) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo camera ``pos`` [m] and ``quat`` (w, x, y, z) in ``base_link`` for a camera body ``mount``,
    as the robot model places it (:func:`sim.world.robot_model.camera_rotation`)."""
    return mount.translation.copy(), mujoco_quat(camera_rotation(mount))


def mujoco_fovy_deg(intr: CameraIntrinsics) -> float:
    """The MuJoCo camera ``fovy`` [deg] (vertical field of view) of pinhole intrinsics."""
    return math.degrees(intr.vfov)


# D455 depth precision: 1.4 % of 4 m and 3.4 % of 8 m (1σ) -> σ = c z^p with p = log2(0.272 / 0.056).
_D455_SIGMA_4M = 0.014 * 4.0  # [m]
_D455_EXPONENT = math.log2((0.034 * 8.0) / _D455_SIGMA_4M)


@dataclass(frozen=True)
class DepthNoiseModel:
    """D455-like depth error model; z is the planar depth [m].

    precision (1σ) = ``sigma_coeff * z**exponent`` [m]: the defaults fit 1.4 % at 4 m and 3.4 % at 8 m
    (σ/z = 0.014 and 0.034). bias = ``bias_coeff * z**2`` [m] (0.5 % at 4 m). Invalid (0) pixels:
    z < ``z_min`` or z > ``z_max``; a random invalid fraction rising linearly from 0 at ``fade_start``
    to ``far_invalid_prob`` at ``z_max``; incidence angles with cos below ``grazing_cos``; depth edges
    where a neighbour differs by more than ``edge_rel_jump`` relative; and ``dropout_prob`` everywhere.
    Depth is quantised to ``quantum`` [m] (D455 depth unit 1 mm).
    """

    sigma_coeff: float = _D455_SIGMA_4M / 4.0**_D455_EXPONENT
    exponent: float = _D455_EXPONENT
    bias_coeff: float = 0.005 / 4.0
    z_min: float = 0.4
    z_max: float = 12.0
    fade_start: float = 6.0
    far_invalid_prob: float = 0.5
    grazing_cos: float = 0.15
    edge_rel_jump: float = 0.05
    dropout_prob: float = 0.002
    quantum: float = 0.001

    def sigma(self, z):
        """Depth precision 1σ [m] at planar depth z [m]."""
        return self.sigma_coeff * np.power(z, self.exponent)

    def bias(self, z):
        """Systematic depth error [m] at planar depth z [m] (measured = true + bias + noise)."""
        return self.bias_coeff * np.square(z)


def _undistort_grid(intr: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Normalised pinhole coordinates (x, y) (H×W each) of every pixel of the distorted image."""
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)
    und = cv2.undistortPoints(pts, intr.K, np.asarray(intr.dist, dtype=np.float64), None, None, None, crit)
    und = und.reshape(intr.height, intr.width, 2)
    return und[..., 0], und[..., 1]


class CameraSensor:
    """A camera from a :class:`CameraConfig`, rendering the model camera ``spr/camera_<name>``.

    ``sample`` returns a :class:`robot.hal.CameraImage` (RGB uint8, optional depth [m] float32);
    ``label_image`` returns the ground-truth :class:`sim.sensors.labels.LabelImage` for scoring.
    """

    field = "cameras"

    def __init__(
        self,
        model: mujoco.MjModel,
        cfg: CameraConfig,
        rng: np.random.Generator,
        depth_model: DepthNoiseModel = DepthNoiseModel(),
        shadows: bool | None = None,
        camera_name: str | None = None,
        msaa_samples: int | None = None,
    ):
        """``shadows`` None keeps the renderer default (on); ``camera_name`` overrides ``spr/camera_<name>``;
        ``msaa_samples`` sets this renderer's multisampling (None: the model's ``visual/quality offsamples``;
        0 renders about 3x faster on llvmpipe)."""
        self.cfg = cfg
        self.name = cfg.name
        self.period = 1.0 / cfg.rate_hz
        self.rng = rng
        self.depth_model = depth_model
        self.intrinsics = cfg.intrinsics()
        self.mount = cfg.mount.to_mount()
        self.camera_name = camera_name or f"spr/camera_{cfg.name}"
        self.cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera_name)
        if self.cam_id < 0:
            raise ValueError(f"camera '{self.camera_name}' not in the model")
        self._check_pose(model)

        intr = self.intrinsics
        self._distorted = any(abs(d) > 0.0 for d in intr.dist)
        if self._distorted:
            xu, yu = _undistort_grid(intr)
            self._xu, self._yu = xu, yu
            ax = min(np.abs(xu).max(), _MAX_MARGIN_SCALE * intr.width / 2.0 / intr.fx)
            ay = min(np.abs(yu).max(), _MAX_MARGIN_SCALE * intr.height / 2.0 / intr.fy)
            w_src = int(2 * math.ceil(ax * intr.fx + 1.0))
            h_src = int(2 * math.ceil(ay * intr.fy + 1.0))
            self.render_intrinsics = CameraIntrinsics(
                w_src, h_src, intr.fx, intr.fy, (w_src - 1) / 2.0, (h_src - 1) / 2.0
            )
            src = self.render_intrinsics
            self._map_x = (xu * src.fx + src.cx).astype(np.float32)
            self._map_y = (yu * src.fy + src.cy).astype(np.float32)
        else:
            self.render_intrinsics = CameraIntrinsics(
                intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy
            )
        src = self.render_intrinsics
        # Frustum edges at unit distance (continuous pixel edges: pixel i spans [i - 0.5, i + 0.5]).
        self._tan_top = (src.cy + 0.5) / src.fy
        self._tan_bottom = (src.height - 0.5 - src.cy) / src.fy

        # Near clipping plane: MuJoCo's default (1 % of the model extent) is ~1 m in a parking lot and
        # would clip the ground in front of a down-looking camera. Enforce at most NEAR_CLIP [m].
        if model.vis.map.znear * model.stat.extent > NEAR_CLIP:
            model.vis.map.znear = NEAR_CLIP / model.stat.extent
        # The render context reads the offscreen buffer's size and multisampling once, when it is made:
        # this camera's buffer is exactly its image (a larger one costs ~5 % a frame on llvmpipe for the
        # same pixels), and the model keeps its own settings for other renderers.
        gl, quality = model.vis.global_, model.vis.quality
        saved = (int(gl.offwidth), int(gl.offheight), int(quality.offsamples))
        gl.offwidth, gl.offheight = src.width, src.height
        if msaa_samples is not None:
            quality.offsamples = int(msaa_samples)
        self._msaa = int(quality.offsamples)
        try:
            self.renderer = mujoco.Renderer(model, height=src.height, width=src.width)
        finally:
            gl.offwidth, gl.offheight, quality.offsamples = saved
        if shadows is not None:
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
        self._mjcam = mujoco.MjvCamera()
        self._mjcam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._mjcam.fixedcamid = self.cam_id
        self._opt = mujoco.MjvOption()
        self._opt.sitegroup[:] = 0  # sensor sites are bookkeeping, not things a camera sees

        # Sensor noise: a bank of N(0, σ²) samples drawn once; each frame reads it at a random offset.
        n = intr.width * intr.height * 3
        self._noise_len = n
        self._noise = (
            (rng.standard_normal(2 * n, dtype=np.float32) * np.float32(cfg.noise_std))
            if cfg.noise_std > 0
            else None
        )
        self._rgb_src = np.empty((src.height, src.width, 3), dtype=np.uint8)
        self._depth_src = np.empty((src.height, src.width), dtype=np.float32) if cfg.depth else None
        self._labels = None  # sim.sensors.labels.LabelMapper, built on first use

    # ------------------------------------------------------------------ setup helpers
    def _check_pose(self, model: mujoco.MjModel) -> None:
        body = model.body(int(model.cam_bodyid[self.cam_id])).name
        if body != "spr/chassis":
            return
        pos, quat = mount_to_mujoco_camera(self.mount)
        same_q = min(
            np.abs(quat - model.cam_quat[self.cam_id]).max(), np.abs(quat + model.cam_quat[self.cam_id]).max()
        )
        if np.abs(pos - model.cam_pos[self.cam_id]).max() > 1e-6 or same_q > 1e-6:
            warnings.warn(
                f"camera {self.camera_name}: model pose differs from the configured mount {self.mount}",
                stacklevel=2,
            )

    # ------------------------------------------------------------------ rendering
    def _update_scene(self, data: mujoco.MjData) -> None:
        self.renderer.update_scene(data, self._mjcam, self._opt)
        for cam in self.renderer.scene.camera:
            near = cam.frustum_near
            cam.frustum_center = 0.0
            cam.frustum_top = near * self._tan_top
            cam.frustum_bottom = -near * self._tan_bottom

    def render_rgb(self, data: mujoco.MjData, update: bool = True) -> np.ndarray:
        """Noise-free RGB image (H×W×3 uint8) of the delivered camera (distortion applied)."""
        if update:
            self._update_scene(data)
        self.renderer.render(out=self._rgb_src)
        if self._distorted:
            return cv2.remap(
                self._rgb_src, self._map_x, self._map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
            )
        return self._rgb_src.copy()

    def render_depth(self, data: mujoco.MjData, update: bool = True) -> np.ndarray:
        """Noise-free planar depth [m] (H×W float32) aligned with the RGB image."""
        if update:
            self._update_scene(data)
        out = self._depth_src if self._depth_src is not None else None
        self.renderer.enable_depth_rendering()
        try:
            depth = self.renderer.render(out=out)
        finally:
            self.renderer.disable_depth_rendering()
        if self._distorted:
            return cv2.remap(
                depth, self._map_x, self._map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT
            )
        return depth.copy()

    def render_rgbd(self, data: mujoco.MjData, update: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free RGB (H×W×3 uint8) and planar depth [m] (H×W float32) from ONE render pass.

        A depth camera's colour and depth come from the same exposure; reading both buffers of one
        ``mjr_render`` costs about half of :meth:`render_rgb` + :meth:`render_depth` on llvmpipe. The
        depth buffer of the lit pass equals the one of MuJoCo's flat-colour depth pass wherever there is
        geometry (tests/sim/sensors/test_camera.py); only the sky differs (far plane vs skybox), and the
        sky is beyond the depth range. With multisampling the resolved depth is one sample's, a fraction of a
        pixel off the pixel centre (a bias on slanted surfaces), so a multisampled camera renders twice.
        """
        if not self.one_pass:
            if update:
                self._update_scene(data)
            return self.render_rgb(data, update=False), self.render_depth(data, update=False)
        self.render_pass(data, update=update)
        return self.read_back(depth=True)

    @property
    def one_pass(self) -> bool:
        """True when colour and depth come from one :meth:`render_pass` and one :meth:`read_back` (no
        multisampling, and a ``mujoco.Renderer`` whose context this class can drive)."""
        r = self.renderer
        return self._msaa == 0 and all(
            getattr(r, a, None) is not None for a in ("_mjr_context", "_rect", "_scene")
        )

    def render_pass(self, data: mujoco.MjData, update: bool = True) -> None:
        """Issue the render commands of one frame (``mjr_render``; :attr:`one_pass` cameras only).

        A software renderer (llvmpipe) rasterises when the pixels are read, so most of a frame's time is
        spent in the :meth:`read_back` that follows."""
        r = self.renderer
        if update:
            self._update_scene(data)
        if getattr(r, "_gl_context", None) is not None:
            r._gl_context.make_current()
        mujoco.mjr_render(r._rect, r._scene, r._mjr_context)

    def read_back(self, depth: bool | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """RGB (H×W×3 uint8) and, with ``depth`` (None: when the camera has depth), planar depth [m]
        (H×W float32) of the last :meth:`render_pass`, in one ``mjr_readPixels``; distortion applied."""
        r = self.renderer
        want_depth = self.cfg.depth if depth is None else bool(depth)
        if want_depth and self._depth_src is None:
            self._depth_src = np.empty(self._rgb_src.shape[:2], dtype=np.float32)
        zsrc = self._depth_src if want_depth else None
        mujoco.mjr_readPixels(self._rgb_src, zsrc, r._rect, r._mjr_context)
        rgb, zbuf = self._rgb_src, zsrc
        if getattr(r, "_gl_context", None) is not None:  # EGL/OSMesa/GLFW images are bottom-up
            rgb = np.flipud(rgb)
            zbuf = np.flipud(zbuf) if zbuf is not None else None
        z = self._linear_depth(zbuf) if zbuf is not None else None
        if self._distorted:
            rgb = cv2.remap(rgb, self._map_x, self._map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            if z is not None:
                z = cv2.remap(z, self._map_x, self._map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        else:
            rgb = rgb.copy()  # a frame must not alias the render buffer
        return rgb, z

    def _linear_depth(self, zbuf: np.ndarray) -> np.ndarray:
        """Reverse-Z depth-buffer values (``mjDEPTH_ZEROFAR``) to planar depth [m], as
        ``mujoco.Renderer`` does it (float64 arithmetic, float32 result)."""
        model = self.renderer.model
        extent = model.stat.extent
        znear = np.float32(model.vis.map.znear * extent)
        zfar = np.float32(model.vis.map.zfar * extent)
        c_coef = -(zfar + znear) / (zfar - znear)
        d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
        d_coef = np.float32(-0.5) * d_coef
        return (float(d_coef) / (zbuf.astype(np.float64) + float(c_coef))).astype(np.float32)

    def render_segmentation(self, data: mujoco.MjData, update: bool = True) -> np.ndarray:
        """MuJoCo segmentation (H×W×2 int32: object id, object type; -1 = background), distortion applied."""
        if update:
            self._update_scene(data)
        self.renderer.enable_segmentation_rendering()
        try:
            seg = self.renderer.render()
        finally:
            self.renderer.disable_segmentation_rendering()
        if self._distorted:
            ch = [
                cv2.remap(
                    seg[..., k],
                    self._map_x,
                    self._map_y,
                    cv2.INTER_NEAREST,
                    borderMode=cv2.BORDER_CONSTANT,
                    borderValue=-1,
                )
                for k in range(2)
            ]
            seg = np.stack(ch, axis=-1)
        return seg

    # ------------------------------------------------------------------ noise models
    def _apply_photometric(self, rgb: np.ndarray) -> np.ndarray:
        gain = self.cfg.exposure
        if self._noise is None and gain == 1.0:
            return rgb
        img = rgb.astype(np.float32)
        if gain != 1.0:
            img *= np.float32(gain)
        if self._noise is not None:
            off = int(self.rng.integers(0, self._noise_len))
            img += self._noise[off : off + self._noise_len].reshape(img.shape)
        np.clip(img, 0.0, 255.0, out=img)
        return np.rint(img, out=img).astype(np.uint8)

    def _depth_tables(self, shape: tuple[int, int]) -> None:
        """Per-depth look-up tables (1 mm steps up to z_max) and noise banks for :meth:`depth_noise`."""
        m = self.depth_model
        zl = np.arange(0.0, m.z_max + 2 * _LUT_STEP, _LUT_STEP)
        self._lut_sigma = m.sigma(zl).astype(np.float32)
        self._lut_bias = m.bias(zl).astype(np.float32)
        p_far = (
            np.clip((zl - m.fade_start) / max(m.z_max - m.fade_start, 1e-6), 0.0, 1.0) * m.far_invalid_prob
        )
        self._lut_pdrop = (p_far + m.dropout_prob).astype(np.float32)
        n = shape[0] * shape[1]
        self._dnoise_len = n
        self._dbank_normal = self.rng.standard_normal(2 * n, dtype=np.float32)
        self._dbank_uniform = self.rng.random(2 * n, dtype=np.float32)
        h, w = shape
        if self._distorted:
            self._xn, self._yn = self._xu.astype(np.float32), self._yu.astype(np.float32)
        else:
            intr = self.intrinsics
            self._xn = ((np.arange(w, dtype=np.float32) - intr.cx) / intr.fx)[None, :]
            self._yn = ((np.arange(h, dtype=np.float32) - intr.cy) / intr.fy)[:, None]
        self._r2 = (1.0 + self._xn**2 + self._yn**2).astype(np.float32)
        # Full-image copies of xn, yn: a broadcast (1×W or H×1) operand makes a ufunc several times slower.
        self._xn_img = np.ascontiguousarray(np.broadcast_to(self._xn, shape), dtype=np.float32)
        self._yn_img = np.ascontiguousarray(np.broadcast_to(self._yn, shape), dtype=np.float32)
        # Dropout test u >= pdrop[i] as i < k(u), k(u) = #{table entries <= u}: exact because the table is
        # non-decreasing in depth (checked), and it saves a table look-up per pixel and frame.
        lut = self._lut_pdrop
        self._dbank_uidx = (
            np.searchsorted(lut, self._dbank_uniform, side="right").astype(np.intp)
            if np.all(lut[1:] >= lut[:-1])
            else None
        )
        # Scratch images reused by every frame: 4 float32, 3 bool, 1 LUT index image (intp: np.take's type).
        self._dbuf_shape = tuple(shape)
        self._dbuf_f = tuple(np.empty(shape, np.float32) for _ in range(4))
        self._dbuf_b = tuple(np.empty(shape, np.bool_) for _ in range(3))
        self._dbuf_idx = np.empty(shape, np.intp)

    def _bank(self, bank: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        off = int(self.rng.integers(0, self._dnoise_len))
        return bank[off : off + self._dnoise_len].reshape(shape)

    def depth_noise(self, depth: np.ndarray) -> np.ndarray:
        """Apply :attr:`depth_model` to a true planar depth image [m] (H×W); invalid pixels are 0.

        Per-pixel noise is read from banks of N(0,1) and U(0,1) samples drawn once from the sensor's
        generator, at a random offset per frame (cheap, seeded, different every frame).

        Every step is the plain float32 formula in the same operation order (bit-identical results, see
        tests/sim/sensors/test_camera.py), computed in place in scratch buffers made once per image size.
        """
        m = self.depth_model
        z = np.ascontiguousarray(depth, dtype=np.float32)
        if getattr(self, "_dnoise_len", None) != z.size or self._dbuf_shape != z.shape:
            self._depth_tables(z.shape)
        t0, t1, t2, t3 = self._dbuf_f
        keep, bad, tmp = self._dbuf_b
        idx = self._dbuf_idx
        # Valid range (False for NaN).
        np.greater_equal(z, np.float32(m.z_min), out=keep)
        np.less_equal(z, np.float32(m.z_max), out=tmp)
        keep &= tmp
        # Depth edges (flying pixels): relative jump |za - zb| > edge_rel_jump min(za, zb) to a 4-neighbour.
        # Neighbour pairs as flat contiguous slices: (p, p + 1) and (p, p + w); a (p, p + 1) pair across a
        # row end is no neighbour pair and is cleared.
        w = z.shape[1]
        n = z.size
        zf, badf, tmpf = z.reshape(-1), bad.reshape(-1), tmp.reshape(-1)
        d, lo = t0.reshape(-1), t1.reshape(-1)
        thr = np.float32(m.edge_rel_jump)
        bad.fill(False)
        for k in (1, w):
            za, zb, dk, lok, jump = zf[k:], zf[:-k], d[: n - k], lo[: n - k], tmpf[: n - k]
            np.subtract(za, zb, out=dk)
            np.abs(dk, out=dk)
            np.minimum(za, zb, out=lok)
            lok *= thr
            np.greater(dk, lok, out=jump)
            if k == 1:
                jump[w - 1 :: w] = False
            badf[k:] |= jump
            badf[:-k] |= jump
        np.invert(bad, out=bad)
        keep &= bad
        # Grazing incidence. With P = z (xn, yn, 1) and gu = dz/dxn, gv = dz/dyn, the surface normal is
        # n ∝ (-gu, -gv, gu xn + gv yn + z) and cos(incidence) = z / (|n| |(xn, yn, 1)|).
        # gu, gv = np.gradient(z) * (fx, fy): central differences d / 2, one-sided d on the border. The
        # border d is doubled and everything scaled by f / 2: power-of-two factors, so d / 2 * f exactly.
        intr = self.intrinsics
        gu, gv, nz, scratch = t0, t1, t2, t3
        for g, k, f in ((gu, 1, intr.fx), (gv, w, intr.fy)):
            gf = g.reshape(-1)
            np.subtract(zf[2 * k :], zf[: -2 * k], out=gf[k:-k])
            g2, z2 = (g, z) if k == 1 else (g.T, z.T)  # border: first/last column (row)
            np.subtract(z2[:, 1], z2[:, 0], out=g2[:, 0])
            np.subtract(z2[:, -1], z2[:, -2], out=g2[:, -1])
            g2[:, 0] *= np.float32(2.0)
            g2[:, -1] *= np.float32(2.0)
            g *= np.float32(f) * np.float32(0.5)
        np.multiply(gu, self._xn_img, out=nz)
        np.multiply(gv, self._yn_img, out=scratch)
        nz += scratch
        nz += z
        np.multiply(gu, gu, out=gu)
        np.multiply(gv, gv, out=gv)
        gu += gv
        np.multiply(nz, nz, out=nz)
        gu += nz  # |n|^2
        gu *= np.float32(m.grazing_cos**2)
        gu *= self._r2
        np.multiply(z, z, out=gv)
        np.less(gv, gu, out=bad)  # grazing
        np.invert(bad, out=bad)
        keep &= bad
        # Look-up tables at 1 mm steps. Pixels outside [z_min, z_max] are dropped anyway: their index is
        # only kept inside the tables (upper clamp before the cast, lower clamp by np.take).
        np.minimum(z, np.float32(m.z_max + _LUT_STEP), out=scratch)
        scratch *= np.float32(1.0 / _LUT_STEP)
        np.copyto(idx, scratch, casting="unsafe")
        # Range-dependent dropout (the uniform bank is read before the normal bank).
        if self._dbank_uidx is not None:
            np.less(idx, self._bank(self._dbank_uidx, z.shape), out=bad)
        else:
            np.take(self._lut_pdrop, idx, out=scratch, mode="clip")
            np.greater_equal(self._bank(self._dbank_uniform, z.shape), scratch, out=bad)
        keep &= bad
        # Bias and range-dependent noise, quantisation; 0 where invalid.
        noisy = np.take(self._lut_sigma, idx, mode="clip")
        noisy *= self._bank(self._dbank_normal, z.shape)
        np.take(self._lut_bias, idx, out=scratch, mode="clip")
        noisy += scratch
        noisy += z
        if m.quantum > 0:
            noisy *= np.float32(1.0 / m.quantum)
            np.rint(noisy, out=noisy)
            noisy *= np.float32(m.quantum)
        np.maximum(noisy, np.float32(0.0), out=noisy)
        noisy *= keep
        return noisy

    # ------------------------------------------------------------------ SimSensor
    def sample(self, model: mujoco.MjModel, data: mujoco.MjData, stamp: float) -> CameraImage:
        """Render the camera now; ``stamp`` [s] goes into the image."""
        self._update_scene(data)
        if self.cfg.depth:
            rgb, depth = self.render_rgbd(data, update=False)
            rgb, depth = self._apply_photometric(rgb), self.depth_noise(depth)
        else:
            rgb, depth = self._apply_photometric(self.render_rgb(data, update=False)), None
        return CameraImage(
            stamp=stamp,
            name=self.name,
            image=rgb,
            intrinsics=self.intrinsics,
            extrinsics=self.mount,
            depth=depth,
        )

    def label_image(self, model: mujoco.MjModel, data: mujoco.MjData, stamp: float = 0.0):
        """Ground-truth :class:`sim.sensors.labels.LabelImage` of this camera now (scoring only)."""
        from sim.sensors.labels import LabelMapper

        if self._labels is None or self._labels.model is not model:
            self._labels = LabelMapper(model)
        seg = self.render_segmentation(data)
        return self._labels.label(
            seg, stamp=stamp, camera=self.name, intrinsics=self.intrinsics, extrinsics=self.mount
        )

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
