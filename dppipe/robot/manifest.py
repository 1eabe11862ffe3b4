"""The robot manifest: which model file, which sites are the six keypoints, which joints move.

`manifests/robots/<name>.yaml` is validated by `RobotManifest`; `model` is resolved relative to the
manifest file, or, when it starts with `pkg:`, relative to the installed `dppipe` package
(`pkg:robot/assets/openarm_inspire.xml`).
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, model_validator

from dppipe.errors import ConfigError
from dppipe.manifest import Frozen, load_yaml, parse

FINGERS = ("thumb", "index", "middle", "ring", "pinky")


class Coupling(Frozen):
    """A passive joint that follows an actuated one: q[joint] = ratio * q[source] + offset."""

    joint: str
    source: str
    ratio: float
    offset: float = 0.0


class ClosingOffset(Frozen):
    """What contact-force injection adds to one finger's actuated joints while its grip bit is on."""

    finger: str = Field(description="thumb | index | middle | ring | pinky")
    joints: dict[str, float] = Field(description="actuated joint -> closing offset (rad), ramped in")

    @model_validator(mode="after")
    def _finger(self):
        if self.finger not in FINGERS:
            raise ValueError(f"finger must be one of {FINGERS}, got '{self.finger}'")
        return self


class RobotManifest(Frozen):
    name: str
    model: str = Field(description="MJCF (or URDF) file; relative to this manifest, or 'pkg:...'.")
    keypoint_sites: tuple[str, str, str, str, str, str] = Field(
        description="Sites for [wrist, thumb tip, index tip, middle tip, ring tip, pinky tip]."
    )
    arm_joints: list[str] = Field(default_factory=list, description="Arm joints, base to wrist.")
    hand_joints: list[str] = Field(description="Actuated hand joints (one per hand actuator).")
    actuators: dict[str, str] = Field(
        default_factory=dict, description="actuated joint -> actuator name in the model (position servo)."
    )
    couplings: list[Coupling] = Field(default_factory=list)
    closing_offsets: list[ClosingOffset] = Field(default_factory=list)
    ramp_time_s: float = Field(default=0.3, gt=0, description="Time to ramp a closing offset fully in.")
    rest_posture: dict[str, float] = Field(default_factory=dict, description="Null-space pull target (rad).")
    base_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    camera: str | None = Field(default=None, description="Name of the ego-view (left) camera in the model.")

    @property
    def actuated_joints(self) -> list[str]:
        return list(self.arm_joints) + list(self.hand_joints)

    @model_validator(mode="after")
    def _consistent(self):
        act = set(self.actuated_joints)
        for c in self.couplings:
            if c.source not in act:
                raise ValueError(f"coupling of '{c.joint}' names source '{c.source}', not an actuated joint")
        for off in self.closing_offsets:
            bad = set(off.joints) - set(self.hand_joints)
            if bad:
                raise ValueError(f"closing offset for {off.finger} names non-hand joints {sorted(bad)}")
        return self

    def model_path(self, manifest_dir: Path | None = None) -> Path:
        if self.model.startswith("pkg:"):
            import dppipe

            return Path(dppipe.__file__).parent / self.model[4:]
        p = Path(self.model)
        return p if p.is_absolute() or manifest_dir is None else manifest_dir / p


def load_robot(path: str | Path) -> tuple[RobotManifest, Path]:
    """Load and validate a robot manifest; returns it and the resolved model file."""
    path = Path(path)
    robot = parse(RobotManifest, load_yaml(path), str(path))
    model = robot.model_path(path.parent)
    if not model.exists():
        raise ConfigError(f"{path}: model file '{robot.model}' not found (looked at {model})")
    return robot, model


def resolve_robot_path(path: str | Path) -> Path:
    """A robot manifest named in params: absolute, else relative to the working directory, else to the
    project root (where the shipped manifests live)."""
    p = Path(path)
    root = Path(__file__).resolve().parents[2]
    candidates = [p] if p.is_absolute() else [Path.cwd() / p, root / p]
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(f"robot manifest '{path}' not found (looked at {', '.join(map(str, candidates))})")
