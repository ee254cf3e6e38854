"""The SPR as an MJCF model, generated from one :class:`robot.config.RobotConfig`.

Structure (all names ``spr/...``)::

    spr/chassis            freejoint spr/root; body frame = base_link (rear-axle centre, ground level, x fwd)
    ├─ spr/wheel_rl, _rr   rear wheels: hinges about y
    ├─ spr/diff            the differential's carrier (hinge about y at the rear axle), armature = the motor
    │                      rotor reflected through the reduction; driven by spr/drive
    ├─ spr/steer           virtual (bicycle) steering hinge about z at the front-axle centre, ±max_steer,
    │                      armature = reflected steering-motor inertia, linkage damping; spr/steer_motor
    └─ spr/knuckle_fl, _fr knuckle hinges about z, coupled to spr/steer by joint equalities whose quartic
       └─ spr/wheel_fl,_fr polycoef is fitted to the Ackermann relation; free-rolling wheel hinges about y

Dynamics:

* **Open differential**: the carrier is a joint of its own, ``spr/diff``, tied to the wheels by the
  equality ``spr/open_diff``, which holds the fixed tendon ``spr/diff_balance`` = q_diff − ½(q_rl + q_rr)
  at zero. The drive actuator turns the carrier; the constraint hands each rear wheel half its torque and
  lets the wheels turn at different speeds. The motor rotor's inertia reflected through the 22:1
  reduction, J_m·G², is the carrier joint's ``armature``, so the motor sees J_m·G² + 2·I_wheel when both
  wheels turn together and the rotor stays still (no rotor inertia) when they turn against each other.
  (An armature on a tendon over the two wheel hinges cannot say this: the wheels are separate branches
  of the tree, and MuJoCo keeps only the diagonal of J_m·G²·JᵀJ, i.e. half the rotor in straight driving
  and a quarter of it on each wheel against the differential's own motion.)
* **BLDC drive** ``spr/drive``: ctrl = motor phase current [A] (ctrlrange = current limit), torque on the
  carrier = Kt·G·I [N m]. The back-EMF fall-off near no-load speed (the VESC's current loop
  runs out of voltage) and the duty/brake modes are applied by the backend (``sim/backend.py``), which
  turns every command into a current before it reaches this actuator.
* **Steering DC motor** ``spr/steer_motor`` (12 V motor, rack and pinion, Roboclaw PWM): ctrl = PWM in
  [-1, 1]; torque at the steering axis = T_stall·pwm − (T_stall/ω_noload)·ω, i.e. torque-limited at
  stall and rate-limited at ω_noload = max_rate; MuJoCo's affine bias makes the back-EMF term implicit.
* **Tyres**: the collision geom is an ellipsoid (radii r, w/2, r; condim 3, sliding friction
  ``drive.wheel_friction``; ``priority`` so the wheel friction wins against any ground) with a visual-only
  cylinder (group 2). A cylinder's flat tread touches the plane at two rim points a tyre width apart,
  whose Coulomb friction resists steering with μ·N·w/2 ≈ 10 N m per wheel even while rolling and stalled
  the 6 N m steering motor at ~2°; the ellipsoid's single contact point under the kingpin does not. Rolling resistance is a
  constant joint ``frictionloss`` on each wheel hinge, C_rr·(m g / 4)·r [N m].
* **Suspension: rigid.** The lot is flat asphalt driven at ≤ 2 m/s and the real SPR has no sprung
  suspension worth modelling at this fidelity; a rigid chassis keeps the model fast and deterministic
  and the contact softness (solref) stands in for tyre compliance. Four rigid wheels on a flat plane stay
  in contact; on uneven ground one may lift, which is what the real rigid robot does too.
* **Collision masks**: front wheels are grandchildren of the chassis, so the parent–child filter does not
  exclude them. Chassis geoms use contype=1/conaffinity=2, wheels contype=1/conaffinity=0: both collide
  with the world (default contype=conaffinity=1) but never with each other.

Sensors: gyro ``spr/imu_gyro`` and accelerometer ``spr/imu_accel`` at site ``spr/imu``; sites
``spr/lidar``, ``spr/lrf``, ``spr/gnss`` at the config mounts (site frame = sensor body frame); one
camera ``spr/camera_<name>`` per config camera, oriented so that the render is the pinhole image of
``CameraIntrinsics.from_fov`` for its mount (MuJoCo cameras look along local −z with +y up, so
R_cam = Mount.rotation · R_BODY_FROM_OPTICAL · diag(1, −1, −1); fovy = the vertical FOV).

The shipped ``assets/spr/robot.xml`` and ``scene.xml`` are this generator's output for the default config
(a test keeps them equal). Angles in the XML are degrees (MJCF default); ``polycoef`` acts on qpos [rad].
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np

from perception.geometry import R_BODY_FROM_OPTICAL, Mount
from robot.config import ConfigError, RobotConfig
from sim.streams import install_mujoco_hook

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "spr"
ROBOT_XML_PATH = ASSETS / "robot.xml"
SCENE_XML_PATH = ASSETS / "scene.xml"

WHEEL_MASS = 3.0
"""[kg] one wheel with tyre."""
KNUCKLE_MASS = 1.0
"""[kg] one steering knuckle."""
STEER_ARMATURE = 0.02
"""[kg m²] reflected rotor inertia of the steering motor at the steering axis (below about
0.01 the steering coupling goes unstable)."""
KNUCKLE_ARMATURE = 0.002
"""[kg m²] knuckle hinge armature (linkage inertia)."""
LINK_BODY_MASS = 0.05
"""[kg] each of the two linkage bodies (steering axis, differential carrier); their inertia is in the
joints' armature."""
DIFF_SOLREF = (0.005, 1.0)
"""Open-differential constraint: time constant [s], damping ratio."""
DIFF_SOLIMP = (0.99, 0.999, 0.001)
"""Open-differential constraint impedance: the carrier stays within ~0.3 mrad of the wheels' mean at the
full 40 A (the default 0.9–0.95 lets it wind up by 1.5 mrad), a stand-in for driveline compliance."""
BODY_CLEARANCE = 0.15
"""[m] underside of the chassis box above the ground."""
EQUALITY_SOLREF = (0.005, 1.0)
"""Ackermann coupling stiffness: time constant [s], damping ratio."""
WHEEL_SOLREF = (0.01, 1.0)
"""Tyre contact: time constant [s], damping ratio (stands in for tyre compliance)."""
ACKERMANN_FIT_TOL_DEG = 0.1
"""[deg] refuse a geometry whose quartic Ackermann fit is worse than this."""

install_mujoco_hook()

NAME_PREFIX = "spr/"
"""Every element of the robot is named ``spr/...``."""

_CAM_FROM_OPTICAL = np.diag([1.0, -1.0, -1.0])  # MuJoCo camera frame (x right, y up, z back) vs optical


def ackermann_angles(delta, wheelbase: float, track: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right front wheel angles [rad] for virtual (bicycle) steering angle ``delta`` [rad].

    tan δ_left = L tan δ / (L − W/2 tan δ), tan δ_right = L tan δ / (L + W/2 tan δ), i.e.
    δ_in/out = arctan(L / (L/tan δ ∓ W/2)) with the inner wheel on the side the robot turns to.
    """
    t = np.tan(np.asarray(delta, dtype=float))
    half = track / 2.0
    return np.arctan2(wheelbase * t, wheelbase - half * t), np.arctan2(wheelbase * t, wheelbase + half * t)


def ackermann_polycoef(
    wheelbase: float, track: float, max_steer: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Quartic fits q_wheel = Σ c_k δ^k (k = 0..4) for the left and right knuckles over ±max_steer.

    Returns (left coefficients, right coefficients, worst fit error [rad]); c_0 is forced to 0.
    """
    d = np.linspace(-max_steer * 1.02, max_steer * 1.02, 401)
    left, right = ackermann_angles(d, wheelbase, track)
    powers = np.column_stack([d**k for k in range(1, 5)])
    out, worst = [], 0.0
    for target in (left, right):
        c, *_ = np.linalg.lstsq(powers, target, rcond=None)
        worst = max(worst, float(np.max(np.abs(powers @ c - target))))
        out.append(np.concatenate([[0.0], c]))
    return out[0], out[1], worst


def mujoco_quat(rot: np.ndarray) -> np.ndarray:
    """MuJoCo quaternion (w, x, y, z) of a 3×3 rotation matrix, the sign chosen so that w ≥ 0."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=float).reshape(9))
    if q[0] < 0:
        q = -q
    return q


def _f(x: float) -> str:
    s = f"{float(x):.9g}"
    return "0" if s in ("-0", "0") else s


def _v(xs) -> str:
    return " ".join(_f(x) for x in xs)


def _pose_attrs(m: Mount, rot: np.ndarray | None = None) -> str:
    r = m.rotation if rot is None else rot
    return f'pos="{_v(m.translation)}" quat="{_v(mujoco_quat(r))}"'


def camera_rotation(mount: Mount) -> np.ndarray:
    """Orientation (3×3) of the MuJoCo camera frame in base_link for a camera body ``mount``: the MuJoCo
    camera (looking along its −z, +y up) sees what the optical frame (z forward, y down) sees."""
    return mount.rotation @ R_BODY_FROM_OPTICAL @ _CAM_FROM_OPTICAL


def robot_xml(cfg: RobotConfig, prefix: str = NAME_PREFIX) -> str:
    """The robot alone as MJCF text (a ``<mujoco>`` document with worldbody, tendon, equality,
    actuator and sensor sections); deterministic for a given config. Every name starts with ``prefix``:
    the standalone ``robot.xml`` keeps ``spr/``; :func:`attach_robot` asks for bare names and attaches them
    under the prefix."""
    p = prefix
    g, dr, st, sen = cfg.geometry, cfg.drive, cfg.steering, cfg.sensors
    L, W, r, w = g.wheelbase, g.track, g.tire_radius, g.tire_width
    cl, cr, worst = ackermann_polycoef(L, W, g.max_steer)
    if math.degrees(worst) > ACKERMANN_FIT_TOL_DEG:
        raise ConfigError(
            f"geometry: quartic Ackermann fit error {math.degrees(worst):.3f} deg exceeds "
            f"{ACKERMANN_FIT_TOL_DEG} deg for max_steer_deg={g.max_steer_deg}"
        )
    grav = 9.81
    # the bodies below the chassis, (mass [kg], x [m]), all on the axle height r
    small = [(2 * WHEEL_MASS + LINK_BODY_MASS, 0.0), (2 * WHEEL_MASS + 2 * KNUCKLE_MASS + LINK_BODY_MASS, L)]
    n_small = sum(mk for mk, _ in small)
    m_chassis = g.mass - n_small
    if m_chassis <= 1.0:
        raise ConfigError(f"geometry.mass: {g.mass} kg is too light for wheels and knuckles ({n_small} kg)")
    # chassis inertial chosen so the whole robot's COM sits at (L/2, 0, com_height)
    z_c = (g.mass * g.com_height - n_small * r) / m_chassis
    x_c = (g.mass * L / 2 - sum(mk * xk for mk, xk in small)) / m_chassis
    bl, bw, bh = g.body_length, g.body_width, g.height - BODY_CLEARANCE
    ixx = m_chassis * (bw**2 + bh**2) / 12.0
    iyy = m_chassis * (bl**2 + bh**2) / 12.0
    izz = m_chassis * (bl**2 + bw**2) / 12.0
    box_c = (bl / 2.0 - g.rear_overhang, 0.0, BODY_CLEARANCE + bh / 2.0)
    roll_torque = dr.rolling_resistance * g.mass * grav / 4.0 * r
    w_nl_steer = math.radians(st.max_rate_deg_s)
    kt_g = dr.torque_constant * dr.gear_ratio
    friction = f"{_f(dr.wheel_friction)} 0.005 0.0001"
    maxs = g.max_steer_deg

    def wheel(name: str, pos, extra_joint: str = "") -> str:
        return (
            f'<body name="{p}wheel_{name}" pos="{_v(pos)}">\n'
            f'  <joint name="{p}wheel_{name}" type="hinge" axis="0 1 0" frictionloss="{_f(roll_torque)}"'
            f' damping="0.01"{extra_joint}/>\n'
            f'  <geom name="{p}wheel_{name}" type="ellipsoid" size="{_f(r)} {_f(w / 2)} {_f(r)}"'
            f' mass="{_f(WHEEL_MASS)}" contype="1" conaffinity="0" condim="3" priority="1"'
            f' friction="{friction}" solref="{_v(WHEEL_SOLREF)}" group="3" rgba="0.1 0.1 0.1 1"/>\n'
            f'  <geom name="{p}tyre_{name}" type="cylinder" size="{_f(r)} {_f(w / 2)}" zaxis="0 1 0"'
            f' contype="0" conaffinity="0" mass="0" group="2" rgba="0.1 0.1 0.1 1"/>\n'
            f'  <geom name="{p}hub_{name}" type="box" size="{_f(r * 0.6)} {_f(w / 2 + 0.002)} {_f(r * 0.08)}"'
            f' contype="0" conaffinity="0" mass="0" group="2" rgba="0.7 0.7 0.7 1"/>\n'
            f"</body>"
        )

    def knuckle(side: str, y: float) -> str:
        inner = wheel(side, (0.0, 0.0, 0.0))
        inner = "\n".join("  " + ln for ln in inner.splitlines())
        return (
            f'<body name="{p}knuckle_{side}" pos="{_v((L, y, r))}">\n'
            f'  <inertial pos="0 0 0" mass="{_f(KNUCKLE_MASS)}" diaginertia="0.004 0.004 0.004"/>\n'
            f'  <joint name="{p}knuckle_{side}" type="hinge" axis="0 0 1" armature="{_f(KNUCKLE_ARMATURE)}"'
            f' damping="0.05"/>\n'
            f"{inner}\n"
            f"</body>"
        )

    sites = []
    for name, mc in (
        ("imu", sen.imu.mount),
        ("lidar", sen.lidar.mount),
        ("lrf", sen.lrf.mount),
        ("gnss", sen.gnss.mount),
    ):
        sites.append(
            f'<site name="{p}{name}" {_pose_attrs(mc.to_mount())} size="0.02" type="box" group="3"'
            f' rgba="0.9 0.3 0.1 1"/>'
        )
    cams = []
    for c in sen.cameras:
        mnt = c.mount.to_mount()
        fovy = math.degrees(c.intrinsics().vfov)
        cams.append(
            f'<camera name="{p}camera_{c.name}" mode="fixed" {_pose_attrs(mnt, camera_rotation(mnt))}'
            f' fovy="{_f(fovy)}" resolution="{c.width} {c.height}"/>'
        )

    chassis_inner = "\n".join(
        [
            f'<freejoint name="{p}root"/>',
            f'<inertial pos="{_v((x_c, 0.0, z_c))}" mass="{_f(m_chassis)}" diaginertia="{_v((ixx, iyy, izz))}"/>',
            f'<geom name="{p}body" type="box" pos="{_v(box_c)}" size="{_v((bl / 2, bw / 2, bh / 2))}"'
            f' contype="1" conaffinity="2" condim="3" mass="0" group="2" rgba="0.85 0.85 0.9 1"/>',
            *sites,
            *cams,
            wheel("rl", (0.0, W / 2, r)),
            wheel("rr", (0.0, -W / 2, r)),
            f'<body name="{p}diff" pos="{_v((0.0, 0.0, r))}">',
            f'  <inertial pos="0 0 0" mass="{_f(LINK_BODY_MASS)}" diaginertia="1e-05 1e-05 1e-05"/>',
            f'  <joint name="{p}diff" type="hinge" axis="0 1 0" armature="{_f(dr.motor_inertia * dr.gear_ratio**2)}"/>',
            "</body>",
            f'<body name="{p}steer" pos="{_v((L, 0.0, r))}">',
            f'  <inertial pos="0 0 0" mass="{_f(LINK_BODY_MASS)}" diaginertia="1e-05 1e-05 1e-05"/>',
            f'  <joint name="{p}steer" type="hinge" axis="0 0 1" range="{_f(-maxs)} {_f(maxs)}"'
            f' armature="{_f(STEER_ARMATURE)}" damping="{_f(st.damping)}"/>',
            "</body>",
            knuckle("fl", W / 2),
            knuckle("fr", -W / 2),
        ]
    )
    chassis_inner = "\n".join("      " + ln for ln in chassis_inner.splitlines())
    return f"""<mujoco model="{cfg.name}">
  <!-- Generated by sim/world/robot_model.py from robot.config.RobotConfig; do not edit by hand. -->
  <worldbody>
    <body name="{p}chassis" pos="0 0 0">
{chassis_inner}
    </body>
  </worldbody>
  <tendon>
    <fixed name="{p}diff_balance">
      <joint joint="{p}diff" coef="1"/>
      <joint joint="{p}wheel_rl" coef="-0.5"/>
      <joint joint="{p}wheel_rr" coef="-0.5"/>
    </fixed>
  </tendon>
  <equality>
    <tendon name="{p}open_diff" tendon1="{p}diff_balance" solref="{_v(DIFF_SOLREF)}" solimp="{_v(DIFF_SOLIMP)}"/>
    <joint name="{p}ackermann_fl" joint1="{p}knuckle_fl" joint2="{p}steer" polycoef="{_v(cl)}" solref="{_v(EQUALITY_SOLREF)}"/>
    <joint name="{p}ackermann_fr" joint1="{p}knuckle_fr" joint2="{p}steer" polycoef="{_v(cr)}" solref="{_v(EQUALITY_SOLREF)}"/>
  </equality>
  <actuator>
    <general name="{p}drive" joint="{p}diff" gainprm="{_f(kt_g)}" ctrlrange="{_f(-dr.max_current_a)} {_f(dr.max_current_a)}"/>
    <general name="{p}steer_motor" joint="{p}steer" gainprm="{_f(st.motor_stall_torque)}" biastype="affine" biasprm="0 0 {_f(-st.motor_stall_torque / w_nl_steer)}" ctrlrange="-1 1"/>
  </actuator>
  <sensor>
    <gyro name="{p}imu_gyro" site="{p}imu"/>
    <accelerometer name="{p}imu_accel" site="{p}imu"/>
  </sensor>
</mujoco>
"""


def robot_spec(cfg: RobotConfig, prefix: str = NAME_PREFIX) -> mujoco.MjSpec:
    """The robot alone as an MjSpec, every name starting with ``prefix``."""
    return mujoco.MjSpec.from_string(robot_xml(cfg, prefix))


def attach_robot(spec: mujoco.MjSpec, cfg: RobotConfig, frame: mujoco.MjsFrame) -> None:
    """Attach the robot to ``spec`` at ``frame``, its names under ``spr/`` (the idiom every world uses)."""
    spec.attach(robot_spec(cfg, prefix=""), prefix=NAME_PREFIX, frame=frame)


PHYSICS_DT = 0.002
"""[s] default physics step."""


def scene_xml() -> str:
    """The flat test scene (ground plane ``static/ground/0`` + light) including ``robot.xml``."""
    return f"""<mujoco model="spr_flat">
  <!-- Generated by sim/world/robot_model.py; do not edit by hand. -->
  <include file="robot.xml"/>
  <option timestep="{_f(PHYSICS_DT)}" integrator="implicitfast"/>
  <visual>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <global offwidth="1280" offheight="960"/>
  </visual>
  <asset>
    <texture name="static/grid" type="2d" builtin="checker" rgb1="0.32 0.32 0.33" rgb2="0.36 0.36 0.37" width="512" height="512"/>
    <material name="static/asphalt" texture="static/grid" texrepeat="40 40" reflectance="0"/>
  </asset>
  <worldbody>
    <light name="static/sun" pos="0 0 20" dir="0.3 0.2 -1" directional="true" diffuse="0.8 0.8 0.8"/>
    <geom name="static/ground/0" type="plane" size="100 100 0.1" material="static/asphalt" friction="1 0.005 0.0001"/>
  </worldbody>
</mujoco>
"""


def flat_scene_spec(cfg: RobotConfig, physics_dt: float = PHYSICS_DT) -> mujoco.MjSpec:
    """Ground + light with the robot attached at the origin (:func:`attach_robot`, as worlds do)."""
    spec = mujoco.MjSpec()
    spec.modelname = "spr_flat"
    spec.option.timestep = physics_dt
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.worldbody.add_light(
        name="static/sun", pos=[0, 0, 20], dir=[0.3, 0.2, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    )
    spec.worldbody.add_geom(
        name="static/ground/0",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[100, 100, 0.1],
        rgba=[0.34, 0.34, 0.35, 1],
    )
    attach_robot(spec, cfg, spec.worldbody.add_frame())
    return spec


def write_assets(cfg: RobotConfig | None = None, folder: Path = ASSETS) -> None:
    """Regenerate ``robot.xml`` and ``scene.xml`` (run after changing the default config)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "robot.xml").write_text(robot_xml(cfg or RobotConfig()))
    (folder / "scene.xml").write_text(scene_xml())


if __name__ == "__main__":
    write_assets()
