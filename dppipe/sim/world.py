"""The simulated tabletop: table, the five objects, the container, lights, the ego-view stereo camera.

Frames. MuJoCo's own world is z-up with the table top at z = 0, x to the right of the camera and y away
from it. Everything dppipe sees is in the *left camera frame* (OpenCV: x right, y down, z forward),
which is the pipeline's world frame for a static camera; `Camera.T_cam_from_mj` converts. A MuJoCo
camera looks down its own -z with y up, so its OpenCV frame is its MuJoCo frame turned by
diag(1, -1, -1).

Layout (top view, metres, MuJoCo world):

    y
    ^        cell 2 (-0.05, 0.10)   cell 3 (0.07, 0.10)
    |        cell 0 (-0.05, -0.02)  cell 1 (0.07, -0.02)       container (0.25, 0.05)
    +--> x   camera at (0.04, -0.36, 0.52), the robot's shoulder at (0.20, -0.20, 0.40)

The object's start pose is random within its 2x2 start cell (+-2 cm, any yaw); lights and textures are
random per episode (`Appearance`). Offscreen multisampling is off (`offsamples="0"`): four times faster
on a software GL and the segmentation ids stay exact.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from dppipe.errors import ConfigError

CELLS = np.array([[-0.05, -0.02], [0.07, -0.02], [-0.05, 0.10], [0.07, 0.10]])
CELL_JITTER = 0.02
CONTAINER_XY = np.array([0.25, 0.05])
CONTAINER_INNER_R = 0.085
CONTAINER_WALL_H = 0.055
CATEGORIES = ("bottle", "box", "ball", "towel", "teddy")
CONTAINER_NAME = "bowl"

ROBOT_XML = Path(__file__).resolve().parents[1] / "robot" / "assets" / "openarm_inspire.xml"
ROBOT_BASE_POS = (0.14, -0.20, 0.40)
ROBOT_BASE_QUAT = (0.7071068, 0.0, 0.0, 0.7071068)


# ---------------------------------------------------------------------------------------------------
# Camera
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Camera:
    """ZED 2i-like static stereo head: 120 mm baseline, 1280x720 with fx = 525 px (fx scales with width)."""

    width: int = 640
    height: int = 360
    fx_at_1280: float = 525.0
    baseline: float = 0.12
    center: tuple[float, float, float] = (0.04, -0.36, 0.52)
    look_at: tuple[float, float, float] = (0.09, 0.05, 0.0)
    fps: float = 30.0

    @property
    def fx(self) -> float:
        return self.fx_at_1280 * self.width / 1280.0

    @property
    def fovy_deg(self) -> float:
        return math.degrees(2 * math.atan(self.height / 2 / self.fx))

    def K(self) -> np.ndarray:
        # MuJoCo's principal point is the image centre in OpenGL pixel-edge units; in OpenCV units
        # (pixel centres at integers) that is (W - 1) / 2.
        return np.array([[self.fx, 0, (self.width - 1) / 2], [0, self.fx, (self.height - 1) / 2], [0, 0, 1.0]])

    def R_mj_from_mjcam(self) -> np.ndarray:
        """Columns: the MuJoCo camera's x (right), y (up), z (backwards) in the MuJoCo world."""
        c, t = np.asarray(self.center), np.asarray(self.look_at)
        fwd = (t - c) / np.linalg.norm(t - c)
        right = np.cross(fwd, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        return np.stack([right, up, -fwd], axis=1)

    def left_pos(self) -> np.ndarray:
        return np.asarray(self.center) - 0.5 * self.baseline * self.R_mj_from_mjcam()[:, 0]

    def right_pos(self) -> np.ndarray:
        return np.asarray(self.center) + 0.5 * self.baseline * self.R_mj_from_mjcam()[:, 0]

    def T_mj_from_cam(self) -> np.ndarray:
        """The left camera's OpenCV frame in the MuJoCo world."""
        T = np.eye(4)
        T[:3, :3] = self.R_mj_from_mjcam() @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = self.left_pos()
        return T

    def T_cam_from_mj(self) -> np.ndarray:
        return np.linalg.inv(self.T_mj_from_cam())

    def sidecar_fields(self) -> dict:
        """Intrinsics and stereo for `dppipe.io.sidecar.Sidecar` (world = left camera: no extrinsics)."""
        from dppipe.io.sidecar import Intrinsics, Stereo

        K = self.K()
        return {
            "fps": self.fps,
            "image_size": (self.width, self.height),
            "intrinsics": Intrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2]),
            "stereo": Stereo(baseline_m=self.baseline),
            "table_plane": self.table_plane(),
        }

    def table_plane(self) -> tuple[float, float, float, float]:
        """The table top (MuJoCo z = 0) in the left camera frame: (n, d) with n.x + d = 0, n up."""
        T = self.T_cam_from_mj()
        n = T[:3, 2]
        return (*(float(x) for x in n), float(-n @ T[:3, 3]))

    def xml(self) -> str:
        R = self.R_mj_from_mjcam()
        xy = " ".join(f"{v:.6f}" for v in np.concatenate([R[:, 0], R[:, 1]]))
        out = []
        for name, pos in (("ego_left", self.left_pos()), ("ego_right", self.right_pos())):
            p = " ".join(f"{v:.6f}" for v in pos)
            out.append(f'<camera name="{name}" pos="{p}" xyaxes="{xy}" fovy="{self.fovy_deg:.6f}"/>')
        return "\n".join(out)


def to_cam(T_cam_from_mj: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """MuJoCo-world points (..., 3) -> camera frame."""
    pts = np.asarray(pts, dtype=np.float64)
    return pts @ T_cam_from_mj[:3, :3].T + T_cam_from_mj[:3, 3]


# ---------------------------------------------------------------------------------------------------
# Objects
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObjectSpec:
    """One task object: a category (decides the shape and the grasp), a size scale and a look."""

    name: str
    category: str
    scale: float = 1.0
    rgba: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)
    rgba2: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)
    texture: str = "flat"  # flat | checker | stripes
    mass: float | None = None

    def __post_init__(self):
        if self.category not in CATEGORIES:
            raise ConfigError(f"object '{self.name}': unknown category '{self.category}'; known: {', '.join(CATEGORIES)}")

    @property
    def half_height(self) -> float:
        """Height of the object's centre above the table when it rests upright."""
        return {"bottle": 0.065, "box": 0.030, "ball": 0.0335, "towel": 0.024, "teddy": 0.047}[self.category] * self.scale

    @property
    def radius(self) -> float:
        """Horizontal half-extent (for clearance and success)."""
        return {"bottle": 0.030, "box": 0.040, "ball": 0.0335, "towel": 0.07, "teddy": 0.05}[self.category] * self.scale


DEFAULT_OBJECTS = {
    "bottle": ObjectSpec("bottle", "bottle", rgba=(0.15, 0.45, 0.85, 1.0), rgba2=(0.9, 0.9, 0.95, 1.0), texture="stripes"),
    "box": ObjectSpec("box", "box", rgba=(0.85, 0.55, 0.2, 1.0), rgba2=(0.95, 0.85, 0.6, 1.0), texture="checker"),
    "ball": ObjectSpec("ball", "ball", rgba=(0.8, 0.9, 0.15, 1.0), rgba2=(0.95, 0.95, 0.9, 1.0), texture="flat"),
    "towel": ObjectSpec("towel", "towel", rgba=(0.85, 0.2, 0.25, 1.0), rgba2=(0.95, 0.9, 0.9, 1.0), texture="stripes"),
    "teddy": ObjectSpec("teddy", "teddy", rgba=(0.55, 0.35, 0.2, 1.0), rgba2=(0.4, 0.25, 0.15, 1.0), texture="flat"),
}


def novel_variant(category: str, rng: np.random.Generator, name: str | None = None) -> ObjectSpec:
    """Another object of the same category: size x0.85-1.15, another colour and texture."""
    base = DEFAULT_OBJECTS[category]
    hue = rng.random(3)
    return replace(
        base,
        name=name or base.name,
        scale=float(rng.uniform(0.85, 1.15)),
        rgba=(*(0.15 + 0.8 * hue), 1.0),
        rgba2=(*(0.15 + 0.8 * rng.random(3)), 1.0),
        texture=str(rng.choice(["flat", "checker", "stripes"])),
    )


def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.ravel(v))


def _object_xml(spec: ObjectSpec, pos, yaw: float) -> tuple[str, str]:
    """(asset xml, body xml) for one object; body name = spec.name, geoms named `<name>/...`."""
    n, s = spec.name, spec.scale
    mat = f"mat_{n}"
    tex = ""
    if spec.texture == "checker":
        tex = f'<texture name="tex_{n}" type="2d" builtin="checker" rgb1="{_f(spec.rgba[:3])}" rgb2="{_f(spec.rgba2[:3])}" width="64" height="64"/>'
        asset = tex + f'<material name="{mat}" texture="tex_{n}" texrepeat="3 3"/>'
    elif spec.texture == "stripes":
        tex = f'<texture name="tex_{n}" type="2d" builtin="gradient" rgb1="{_f(spec.rgba[:3])}" rgb2="{_f(spec.rgba2[:3])}" width="64" height="64"/>'
        asset = tex + f'<material name="{mat}" texture="tex_{n}" texrepeat="4 1"/>'
    else:
        asset = f'<material name="{mat}" rgba="{_f(spec.rgba)}"/>'
    q = (math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))
    cls = 'class="object"'
    if spec.category == "bottle":  # a 13 cm bottle, 6 cm across; body origin at half height
        m = spec.mass or 0.15
        geoms = (
            f'<geom name="{n}/body" {cls} type="cylinder" size="{0.030 * s} {0.045 * s}" pos="0 0 {-0.020 * s}" material="{mat}" mass="{m * 0.8}"/>'
            f'<geom name="{n}/shoulder" {cls} type="cylinder" size="{0.022 * s} {0.010 * s}" pos="0 0 {0.035 * s}" material="{mat}" mass="{m * 0.1}"/>'
            f'<geom name="{n}/neck" {cls} type="cylinder" size="{0.013 * s} {0.010 * s}" pos="0 0 {0.055 * s}" rgba="0.95 0.95 0.95 1" mass="{m * 0.1}"/>'
        )
    elif spec.category == "box":
        m = spec.mass or 0.10
        geoms = f'<geom name="{n}/box" {cls} type="box" size="{0.018 * s} {0.040 * s} {0.030 * s}" material="{mat}" mass="{m}"/>'
    elif spec.category == "ball":
        m = spec.mass or 0.058
        geoms = f'<geom name="{n}/ball" {cls} type="sphere" size="{0.0335 * s}" material="{mat}" mass="{m}" condim="6" friction="1.0 0.02 0.002"/>'
    elif spec.category == "teddy":
        m = spec.mass or 0.12
        fur = f'material="{mat}"'
        geoms = (
            f'<geom name="{n}/torso" {cls} type="ellipsoid" size="{0.036 * s} {0.030 * s} {0.042 * s}" pos="0 0 {-0.003 * s}" {fur} mass="{m * 0.5}"/>'
            f'<geom name="{n}/seat" {cls} type="cylinder" size="{0.030 * s} {0.006 * s}" pos="0 {0.004 * s} {-0.040 * s}" {fur} mass="{m * 0.05}"/>'
            f'<geom name="{n}/head" {cls} type="sphere" size="{0.027 * s}" pos="0 {-0.004 * s} {0.058 * s}" {fur} mass="{m * 0.2}"/>'
            f'<geom name="{n}/ear_l" {cls} type="sphere" size="{0.010 * s}" pos="{-0.020 * s} {-0.002 * s} {0.080 * s}" {fur} mass="{m * 0.01}"/>'
            f'<geom name="{n}/ear_r" {cls} type="sphere" size="{0.010 * s}" pos="{0.020 * s} {-0.002 * s} {0.080 * s}" {fur} mass="{m * 0.01}"/>'
            f'<geom name="{n}/snout" {cls} type="sphere" size="{0.011 * s}" pos="0 {-0.027 * s} {0.052 * s}" rgba="0.85 0.75 0.6 1" mass="{m * 0.01}"/>'
            f'<geom name="{n}/arm_l" {cls} type="capsule" fromto="{-0.030 * s} {-0.006 * s} {0.020 * s} {-0.048 * s} {-0.022 * s} {-0.012 * s}" size="{0.011 * s}" {fur} mass="{m * 0.05}"/>'
            f'<geom name="{n}/arm_r" {cls} type="capsule" fromto="{0.030 * s} {-0.006 * s} {0.020 * s} {0.048 * s} {-0.022 * s} {-0.012 * s}" size="{0.011 * s}" {fur} mass="{m * 0.05}"/>'
            f'<geom name="{n}/leg_l" {cls} type="capsule" fromto="{-0.018 * s} {-0.010 * s} {-0.032 * s} {-0.022 * s} {-0.040 * s} {-0.034 * s}" size="{0.012 * s}" {fur} mass="{m * 0.08}"/>'
            f'<geom name="{n}/leg_r" {cls} type="capsule" fromto="{0.018 * s} {-0.010 * s} {-0.032 * s} {0.022 * s} {-0.040 * s} {-0.034 * s}" size="{0.012 * s}" {fur} mass="{m * 0.08}"/>'
        )
    else:  # towel: a rolled hand towel, a composite of 5 soft segments joined by damped ball joints
        m = spec.mass or 0.08
        r, half, gap = 0.024 * s, 0.010 * s, 0.026 * s

        def seg(k):
            # contype 4 / conaffinity 3: the segments touch the world, the hands and other objects but not
            # each other (neighbours two apart overlap by 16 mm: without this the roll starts exploded).
            # condim 6 with 5 mm rolling friction: cloth flattens where it rests, so a towel roll does not
            # roll away like a rigid cylinder once nudged.
            return (f'<geom name="{n}/seg{k}" {cls} contype="4" conaffinity="3" condim="6" friction="1.0 0.02 0.005" type="capsule" size="{r} {half}" quat="0.7071068 0 0.7071068 0" '
                    f'material="{mat}" mass="{m / 5}"/>')

        joint = 'type="ball" stiffness="0.08" damping="0.01" range="0 0.6"'

        def chain(k, sign):
            if k > 2:
                return ""
            return (f'<body name="{n}/s{"p" if sign > 0 else "m"}{k}" pos="{sign * gap} 0 0">'
                    f'<joint name="{n}/j{"p" if sign > 0 else "m"}{k}" {joint}/>{seg(f"{sign * k:+d}")}{chain(k + 1, sign)}</body>')

        geoms = seg("0") + chain(1, 1) + chain(1, -1)
    body = f'<body name="{n}" pos="{_f(pos)}" quat="{_f(q)}"><freejoint name="{n}/free"/>{geoms}</body>'
    return asset, body


def _container_xml() -> str:
    """A round bowl of 16 wall staves and a floor, fixed to the table.

    The floor (top 6 mm above the table) is a disc to look at and, to collide with, two squares turned 45
    degrees to each other whose corners touch the disc's rim (a star inside it): MuJoCo's native multi-point
    CCD for box-vs-thin-cylinder produced a spurious 13 cm deep contact with a sideways normal that launched
    a released box at 50 m/s; box-box collision is analytic."""
    x, y = CONTAINER_XY
    r, h, t = CONTAINER_INNER_R, CONTAINER_WALL_H, 0.006
    fa = (r + 2 * t) / math.sqrt(2)  # half-size of the floor's collision squares
    staves = []
    for i in range(16):
        a = 2 * math.pi * i / 16
        cx, cy = (r + t) * math.cos(a), (r + t) * math.sin(a)
        q = (math.cos(a / 2), 0, 0, math.sin(a / 2))
        half_w = (r + t) * math.tan(math.pi / 16) + 0.002
        staves.append(
            f'<geom name="{CONTAINER_NAME}/wall{i}" class="world" type="box" size="{t} {half_w:.5f} {h / 2}" '
            f'pos="{cx:.5f} {cy:.5f} {h / 2}" quat="{_f(q)}" material="mat_bowl"/>'
        )
    return (
        f'<body name="{CONTAINER_NAME}" pos="{x} {y} 0">'
        f'<geom name="{CONTAINER_NAME}/floor" class="world" type="cylinder" size="{r + 2 * t} 0.003" pos="0 0 0.003" material="mat_bowl" contype="0" conaffinity="0"/>'
        + "".join(
            f'<geom name="{CONTAINER_NAME}/floor_c{k}" class="world" type="box" size="{fa:.5f} {fa:.5f} 0.003" pos="0 0 0.003" '
            f'quat="{_f((math.cos(k * math.pi / 8), 0, 0, math.sin(k * math.pi / 8)))}" group="3" rgba="0 0 0 0"/>'
            for k in range(2)
        )
        + "".join(staves)
        + "</body>"
    )


# ---------------------------------------------------------------------------------------------------
# Appearance and scene
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Appearance:
    """Randomised per episode: table and backdrop colours, key/fill light directions and strengths."""

    table_rgb1: tuple = (0.55, 0.45, 0.35)
    table_rgb2: tuple = (0.50, 0.40, 0.31)
    backdrop_rgb: tuple = (0.55, 0.56, 0.58)
    bowl_rgba: tuple = (0.92, 0.92, 0.9, 1.0)
    key_pos: tuple = (-0.6, -0.8, 1.4)
    key_diffuse: float = 0.75
    fill_pos: tuple = (0.8, -0.2, 1.0)
    fill_diffuse: float = 0.35
    ambient: float = 0.25

    @staticmethod
    def random(rng: np.random.Generator) -> "Appearance":
        wood = rng.uniform(0.3, 0.75) * np.array([1.0, 0.82, 0.64]) + rng.uniform(-0.05, 0.05, 3)
        return Appearance(
            table_rgb1=tuple(np.clip(wood, 0, 1)),
            table_rgb2=tuple(np.clip(wood * 0.9, 0, 1)),
            backdrop_rgb=tuple(np.clip(rng.uniform(0.35, 0.7) + rng.uniform(-0.05, 0.05, 3), 0, 1)),
            bowl_rgba=(*np.clip(rng.uniform(0.5, 0.95, 3), 0, 1), 1.0),
            key_pos=(float(rng.uniform(-1, 0.2)), float(rng.uniform(-1, -0.3)), float(rng.uniform(1.0, 1.6))),
            key_diffuse=float(rng.uniform(0.55, 0.9)),
            fill_pos=(float(rng.uniform(0.3, 1.0)), float(rng.uniform(-0.5, 0.3)), float(rng.uniform(0.8, 1.3))),
            fill_diffuse=float(rng.uniform(0.2, 0.45)),
            ambient=float(rng.uniform(0.18, 0.32)),
        )


@dataclass(frozen=True)
class Placement:
    """An object at a start pose (MuJoCo world x, y and yaw); z is set from its rest height."""

    spec: ObjectSpec
    x: float
    y: float
    yaw: float = 0.0
    cell: int | None = None


def place_in_cell(spec: ObjectSpec, cell: int, rng: np.random.Generator, jitter: float = CELL_JITTER) -> Placement:
    if not 0 <= cell < len(CELLS):
        raise ConfigError(f"start cell must be 0..{len(CELLS) - 1}, got {cell}")
    x, y = CELLS[cell] + rng.uniform(-jitter, jitter, 2)
    yaw = float(rng.uniform(-math.pi, math.pi))
    for _ in range(20):  # a long object (the towel roll) must not start through the container's wall
        if _clear_of_container(spec, float(x), float(y), yaw):
            break
        yaw = float(rng.uniform(-math.pi, math.pi))
    return Placement(spec, float(x), float(y), yaw, cell)


def _clear_of_container(spec: ObjectSpec, x: float, y: float, yaw: float, margin: float = 0.01) -> bool:
    """The object's footprint (the towel: a segment along its x axis; others: a disc) keeps `margin` from
    the container's outer wall."""
    c = np.asarray(CONTAINER_XY) - [x, y]
    if spec.category == "towel":
        half, r = 0.062 * spec.scale, 0.024 * spec.scale  # roll: 5 segments 26 mm apart, capsule ends
        u = np.array([math.cos(yaw), math.sin(yaw)])
        t = float(np.clip(c @ u, -half, half))
        d = float(np.linalg.norm(c - t * u)) - r
    else:
        d = float(np.linalg.norm(c)) - spec.radius
    return d > CONTAINER_INNER_R + 0.012 + margin


@dataclass(frozen=True)
class Scene:
    """What to build: the agent ('robot', 'human' or 'none'), the objects, the look, the camera."""

    placements: tuple[Placement, ...]
    agent: str = "robot"
    appearance: Appearance = field(default_factory=Appearance)
    camera: Camera = field(default_factory=Camera)
    human: object | None = None  # a dppipe.sim.human.HumanHand (its xml parts) when agent == 'human'

    @property
    def names(self) -> list[str]:
        return [p.spec.name for p in self.placements]


BASE = """<mujoco model="dppipe_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <visual><global offwidth="1280" offheight="720"/><quality shadowsize="1024" offsamples="0"/>
    <headlight ambient="{amb} {amb} {amb}" diffuse="0.1 0.1 0.1" specular="0 0 0"/></visual>
  <default>
    <default class="world"><geom contype="1" conaffinity="3" friction="0.8 0.01 0.0001" solref="0.004 1" solimp="0.95 0.99 0.001 0.5 2"/></default>
    <default class="object"><geom contype="1" conaffinity="3" friction="1.0 0.01 0.0002" condim="4" solref="0.004 1" solimp="0.95 0.99 0.001 0.5 2"/></default>
  </default>
  <asset>
    <texture name="tex_table" type="2d" builtin="checker" rgb1="{t1}" rgb2="{t2}" width="256" height="256" mark="random" random="0.02" markrgb="{t2}"/>
    <material name="mat_table" texture="tex_table" texrepeat="6 4" specular="0.1"/>
    <material name="mat_backdrop" rgba="{bg} 1"/>
    <material name="mat_bowl" rgba="{bowl}" specular="0.3"/>
  </asset>
  <worldbody>
    <light name="key" pos="{kp}" dir="{kd}" diffuse="{kdiff} {kdiff} {kdiff}" castshadow="false"/>
    <light name="fill" pos="{fp}" dir="{fd}" diffuse="{fdiff} {fdiff} {fdiff}" castshadow="false"/>
    <geom name="table" class="world" type="box" size="0.45 0.30 0.02" pos="0.05 0.12 -0.02" material="mat_table"/>
    <geom name="floor" class="world" type="plane" size="3 3 0.1" pos="0 0 -0.75" material="mat_backdrop"/>
    <geom name="backdrop" class="world" type="box" size="1.5 0.02 1.0" pos="0 0.9 0.2" material="mat_backdrop" contype="0" conaffinity="0"/>
    {camera}
  </worldbody>
</mujoco>
"""


def _merge(dst: ET.Element, src: ET.Element) -> None:
    """Append each top-level section of `src` (default, asset, worldbody, equality, ...) into `dst`."""
    for section in src:
        if section.tag in ("compiler", "option", "size", "visual"):
            continue
        target = dst.find(section.tag)
        if target is None:
            target = ET.SubElement(dst, section.tag)
        for child in section:
            target.append(child)


def build_xml(scene: Scene) -> str:
    a = scene.appearance

    def _dir(p):
        p = -np.asarray(p, float)
        return _f(p / np.linalg.norm(p))

    xml = BASE.format(
        amb=a.ambient, t1=_f(a.table_rgb1), t2=_f(a.table_rgb2), bg=_f(a.backdrop_rgb), bowl=_f(a.bowl_rgba),
        kp=_f(a.key_pos), kd=_dir(a.key_pos), kdiff=a.key_diffuse, fp=_f(a.fill_pos), fd=_dir(a.fill_pos),
        fdiff=a.fill_diffuse, camera=scene.camera.xml(),
    )
    root = ET.fromstring(xml)
    assets, bodies = [], [_container_xml()]
    for p in scene.placements:
        asset, body = _object_xml(p.spec, (p.x, p.y, p.spec.half_height + 0.002), p.yaw)
        assets.append(asset)
        bodies.append(body)
    extra = ET.fromstring(f"<mujoco><asset>{''.join(assets)}</asset><worldbody>{''.join(bodies)}</worldbody></mujoco>")
    _merge(root, extra)
    if scene.agent == "robot":
        robot = ET.parse(ROBOT_XML).getroot()
        base = robot.find("worldbody/body[@name='arm_base']")
        base.set("pos", _f(ROBOT_BASE_POS))
        base.set("quat", _f(ROBOT_BASE_QUAT))
        _merge(root, robot)
    elif scene.agent == "human":
        if scene.human is None:
            raise ConfigError("scene with agent 'human' needs a HumanHand")
        _merge(root, ET.fromstring(scene.human.xml()))
    elif scene.agent != "none":
        raise ConfigError(f"scene agent must be 'robot', 'human' or 'none', got '{scene.agent}'")
    return ET.tostring(root, encoding="unicode")


def object_geoms(model, names: list[str]) -> list[np.ndarray]:
    """Geom ids of each named object (all bodies below the object's root body)."""
    out = []
    for n in names:
        root = model.body(n).id
        ids = [g for g in range(model.ngeom) if _root_of(model, model.geom_bodyid[g], root)]
        out.append(np.array(ids, dtype=np.int64))
    return out


def touching_geoms(data, geoms: set[int]) -> list[int]:
    """The geoms in contact with any of `geoms` now (the other side of each such contact; repeats kept)."""
    out = []
    for i in range(data.ncon):
        g1, g2 = int(data.contact[i].geom1), int(data.contact[i].geom2)
        if g1 in geoms:
            out.append(g2)
        elif g2 in geoms:
            out.append(g1)
    return out


def _root_of(model, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = model.body_parentid[body]
    return False


def object_position(model, data, name: str) -> np.ndarray:
    """Centre of mass of an object's bodies (MuJoCo world)."""
    root = model.body(name).id
    bodies = [b for b in range(model.nbody) if _root_of(model, b, root)]
    m = model.body_mass[bodies]
    return (data.xipos[bodies] * m[:, None]).sum(0) / m.sum()


def object_speed(model, data, name: str) -> float:
    root = model.body(name).id
    bodies = [b for b in range(model.nbody) if _root_of(model, b, root)]
    import mujoco

    v = np.zeros(6)
    speeds = []
    for b in bodies:
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, b, v, 0)
        speeds.append(np.linalg.norm(v[3:]))
    return float(max(speeds))


def in_container(model, data, name: str, speed_max: float = 0.05) -> bool:
    """Success: the object's centre is over the container floor, below the rim top + 5 cm, and at rest."""
    p = object_position(model, data, name)
    horizontal = np.linalg.norm(p[:2] - CONTAINER_XY) < CONTAINER_INNER_R
    return bool(horizontal and p[2] < CONTAINER_WALL_H + 0.05 and object_speed(model, data, name) < speed_max)
