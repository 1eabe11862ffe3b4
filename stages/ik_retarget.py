"""ik-retarget: six hand keypoints -> the robot's actuated joint trajectory.

The paper reads a human (or predicted) keypoint trajectory directly as a robot target: "predicted
keypoints -> joint targets by position-only damped-least-squares IK on the wrist and five fingertip
sites of the robot model". This stage does that offline for one episode's hand track
(`dppipe.robot.ik.retarget`): couplings folded into the Jacobian, joint limits, a warm start from frame
to frame and a null-space pull toward the manifest's rest posture. Human hands are not robot hands:
the paper names infeasible targets as its first limitation, so every frame gets its six residuals and
a reachable bit, and the artifact's attrs carry a feasibility report (the unreachable stretches, by
how much, and why: `arm_reachable` is False where even the wrist alone is out of the arm's workspace;
an unreachable frame whose wrist the arm can reach is the hand's shape, the embodiment gap).

Frames: hand_track's keypoints are in the pipeline's world, the static camera's OpenCV frame. With
`keypoint_frame: sim_camera` they are mapped into the robot model's frame through the camera's pose in
the simulated scene (`dppipe.sim.world.Camera`, or `T_scene_from_cam`) and the manifest's base pose;
`robot` takes them as already in the robot model's frame.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from dppipe.errors import StageError
from dppipe.manifest import Backend, Frozen, sha256_hex
from dppipe.robot.manifest import resolve_robot_path
from dppipe.stage import ArraySpec, Context, Outputs, Slot, Stage, register

DEFAULT_ROBOT = "manifests/robots/openarm_inspire.yaml"


class Params(Frozen):
    # --- the robot ---
    robot: str = Field(
        DEFAULT_ROBOT,
        description="Robot manifest (absolute, relative to the working directory, or to the project root). "
        "Its content and its model file's enter the key through the backend digest.",
    )
    keypoint_frame: Literal["sim_camera", "robot"] = Field(
        "sim_camera", description="sim_camera: keypoints in the sim's ego camera frame; robot: in the robot model's frame."
    )
    T_scene_from_cam: tuple[tuple[float, float, float, float], ...] | None = Field(
        None, description="4x4 camera pose in the scene (sim_camera only); default the simulated world's camera."
    )
    # --- the solver ---
    solver: Literal["torch", "mujoco"] = Field(
        "torch", description="torch: batched pytorch-kinematics (offline); mujoco: mj_jacSite at batch 1."
    )
    damping: float = Field(1e-4, gt=0, description="Damping floor λ_min (m); λ² = ½|e|² + λ_min².")
    iterations: int = Field(100, ge=1, description="Iteration cap per frame (with the rest pull), then as many without.")
    rest_weight: float = Field(0.5, ge=0, le=1, description="Null-space pull toward the manifest's rest posture.")
    reach_tolerance_m: float = Field(0.01, gt=0, description="A frame is reachable when all its sites end this close.")
    restarts: int = Field(8, ge=0, description="Random restarts for cold starts and lost tracks.")

    @field_validator("T_scene_from_cam")
    @classmethod
    def _four_by_four(cls, v):
        if v is not None:
            T = np.asarray(v, dtype=np.float64)
            if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
                raise ValueError(f"must be a 4x4 rigid transform with last row [0, 0, 0, 1], got shape {T.shape}")
        return v

    def ik_config(self):
        from dppipe.robot.ik import IKConfig

        return IKConfig(
            damping=self.damping,
            iterations=self.iterations,
            polish_iterations=self.iterations,
            rest_weight=self.rest_weight,
            reach_tolerance_m=self.reach_tolerance_m,
            restarts=self.restarts,
        )


def robot_digest(path: str) -> str:
    """sha256 over the robot manifest's bytes and its model file's bytes."""
    from dppipe.robot.manifest import load_robot

    mpath = resolve_robot_path(path)
    _, model = load_robot(mpath)
    return sha256_hex(mpath.read_bytes() + b"\0" + model.read_bytes())


@register
class IkRetarget(Stage):
    name = "ik_retarget"
    version = "2"
    Params = Params
    mode = "episode"
    slots = {"hand": Slot(default="hand_track", doc="keypoints (T, 6, 3) in the world (camera) frame")}
    doc = "Six keypoints -> actuated joint trajectory by DLS IK, with residuals and a feasibility report."

    def outputs(self, p):
        return {
            "q": ArraySpec("float32", ("T", "J"), doc="actuated joints (rad), order in attrs joint_names"),
            "residuals": ArraySpec("float32", ("T", 6), doc="per-site distance to target (m); NaN where no target"),
            "reachable": ArraySpec("bool", ("T",), doc="all valid sites within reach_tolerance_m"),
            "arm_reachable": ArraySpec("bool", ("T",), doc="the wrist alone within reach_tolerance_m (the arm's workspace)"),
        }

    def backend(self, p):
        return Backend(name=f"ik-{p.solver}", digest=robot_digest(p.robot))

    def run(self, ctx: Context) -> Outputs:
        from dppipe.robot.ik import retarget
        from dppipe.robot.kinematics import RobotKinematics, transform_points

        p = ctx.params
        hand = ctx.inputs["hand"]
        kp = np.asarray(hand.array("keypoints"), dtype=np.float64)
        if kp.ndim != 3 or kp.shape[1:] != (6, 3):
            raise StageError(f"ik_retarget: hand artifact's keypoints have shape {kp.shape}, expected (T, 6, 3)")
        if hand.has("valid"):
            kp = np.where(np.asarray(hand.array("valid"), bool)[:, None, None], kp, np.nan)
        kin = RobotKinematics.load(resolve_robot_path(p.robot))
        if p.keypoint_frame == "sim_camera":
            if p.T_scene_from_cam is not None:
                T_scene_from_cam = np.asarray(p.T_scene_from_cam, dtype=np.float64)
            else:
                from dppipe.sim.world import Camera

                T_scene_from_cam = Camera().T_mj_from_cam()
            kp = transform_points(kin.T_base_from_camera(T_scene_from_cam), kp)
        out = retarget(kp, kin, solver=p.solver, config=p.ik_config(), progress=ctx.progress)
        rep = out.feasibility
        return Outputs(
            arrays={"q": out.q, "residuals": out.residuals, "reachable": out.reachable,
                    "arm_reachable": out.arm_reachable},
            attrs={
                "joint_names": out.joint_names,
                "robot": kin.robot.name,
                "keypoint_frame": p.keypoint_frame,
                "feasibility": rep,
            },
            metrics={
                "reachable_fraction": rep["reachable_fraction"],
                "arm_reachable_fraction": rep["arm_reachable_fraction"],
                "residual_median_mm": rep["residual_median_mm"],
                "residual_p95_mm": rep["residual_p95_mm"],
            },
        )
