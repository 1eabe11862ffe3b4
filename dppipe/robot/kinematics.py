"""Robot kinematics for IK: the actuated-joint parametrisation, MuJoCo FK/Jacobians, a batched torch chain.

The IK variables are the robot's *actuated* joints `u` (arm joints, then hand joints, in manifest order).
Every joint the IK moves is an affine function of them:

    q_chain = A @ u + b        A: (n_chain, n_act), b: (n_chain,)

where the chain joints are the actuated joints followed by the coupled (passive) joints of the manifest
(`q[joint] = ratio * q[source] + offset`). A coupled hand therefore optimises its actuated joints only and
every Jacobian is taken through the coupling matrix: `J_u = J_q @ A`. Joints of the model that are
neither actuated nor coupled stay at the model's `qpos0`.

Two back-ends compute the same quantities:
- MuJoCo (`mj_kinematics` + `mj_comPos` + `mj_jacSite`), batch 1, for the online loop;
- a pytorch-kinematics `Chain` built here directly from the compiled `MjModel` body/joint tree
  (`build_chain_from_mjcf` in pytorch-kinematics 0.10.0 raises a KeyError on mujoco 4's joint type
  ids, and its URDF parser drops `<mimic>`; building from the compiled model avoids both and keeps
  MuJoCo's `qpos0`/`ref` convention), batched, for offline retargeting.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dppipe.errors import ConfigError
from dppipe.robot.manifest import RobotManifest, load_robot

if TYPE_CHECKING:  # pragma: no cover
    import torch

# mjtJoint values (stable across MuJoCo releases; read from mujoco.mjtJoint where we can)
_FREE, _BALL, _SLIDE, _HINGE = 0, 1, 2, 3


def _mat_from_pos_quat(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """4x4 transform from a MuJoCo position and (w, x, y, z) quaternion."""
    import mujoco

    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(quat, dtype=np.float64))
    T = np.eye(4)
    T[:3, :3] = rot.reshape(3, 3)
    T[:3, 3] = pos
    return T


def _translation(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


@dataclasses.dataclass
class RobotKinematics:
    """A loaded robot: its manifest, the MuJoCo model and the actuated-joint parametrisation.

    Build it with `RobotKinematics.load(manifest_path)` or `RobotKinematics.from_manifest(robot, model)`.
    """

    robot: RobotManifest
    model_path: Path
    model: Any  # mujoco.MjModel
    joint_names: list[str]  # actuated joints, the IK variables, in order
    chain_joint_names: list[str]  # actuated + coupled joints
    A: np.ndarray  # (n_chain, n_act) coupling matrix
    b: np.ndarray  # (n_chain,)
    qpos_adr: np.ndarray  # (n_chain,) qpos address of each chain joint
    dof_adr: np.ndarray  # (n_chain,) dof address of each chain joint
    lower: np.ndarray  # (n_act,) joint limits of the actuated joints, tightened by their couplings
    upper: np.ndarray  # (n_act,)
    rest: np.ndarray  # (n_act,) null-space pull target
    site_ids: np.ndarray  # (6,) [wrist, thumb tip, ..., pinky tip]
    qpos0: np.ndarray  # the model's qpos0: every joint the IK does not move stays here

    # --- construction ------------------------------------------------------------------------------
    @classmethod
    def load(cls, manifest_path: str | Path) -> "RobotKinematics":
        robot, model_path = load_robot(manifest_path)
        return cls.from_manifest(robot, model_path, where=str(manifest_path))

    @classmethod
    def from_manifest(cls, robot: RobotManifest, model_path: str | Path, where: str = "") -> "RobotKinematics":
        import mujoco

        where = where or robot.name
        model_path = Path(model_path)
        try:
            model = mujoco.MjModel.from_xml_path(str(model_path))
        except Exception as exc:  # mujoco raises ValueError with the parser's message
            raise ConfigError(f"{where}: could not load robot model {model_path}: {exc}") from exc

        def jid(name: str, what: str) -> int:
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if i < 0:
                have = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, k) for k in range(model.njnt)]
                raise ConfigError(f"{where}: {what} '{name}' is not a joint of {model_path.name}; joints: {have}")
            if model.jnt_type[i] not in (_HINGE, _SLIDE):
                raise ConfigError(f"{where}: {what} '{name}' is a ball or free joint; IK moves hinge/slide joints only")
            return i

        act = robot.actuated_joints
        if len(set(act)) != len(act):
            raise ConfigError(f"{where}: actuated joints repeat a name: {act}")
        coupled = [c.joint for c in robot.couplings]
        dup = set(coupled) & set(act)
        if dup or len(set(coupled)) != len(coupled):
            raise ConfigError(f"{where}: a coupled joint is listed twice or is also actuated: {sorted(dup) or coupled}")
        chain = act + coupled
        ids = [jid(n, "actuated joint") for n in act] + [jid(n, "coupled joint") for n in coupled]
        n_act, n_chain = len(act), len(chain)
        A = np.zeros((n_chain, n_act))
        b = np.zeros(n_chain)
        A[:n_act, :n_act] = np.eye(n_act)
        for k, c in enumerate(robot.couplings):
            A[n_act + k, act.index(c.source)] = c.ratio
            b[n_act + k] = c.offset

        # limits: the actuated joint's own range, intersected with what its coupled joints allow
        lower = np.full(n_act, -np.inf)
        upper = np.full(n_act, np.inf)
        for k, i in enumerate(ids[:n_act]):
            if model.jnt_limited[i]:
                lower[k], upper[k] = model.jnt_range[i]
        for k, c in enumerate(robot.couplings):
            i = ids[n_act + k]
            if not model.jnt_limited[i] or c.ratio == 0:
                continue
            lo, hi = sorted(((model.jnt_range[i][0] - c.offset) / c.ratio, (model.jnt_range[i][1] - c.offset) / c.ratio))
            s = act.index(c.source)
            lower[s], upper[s] = max(lower[s], lo), min(upper[s], hi)
        if np.any(lower > upper):
            bad = [act[k] for k in np.flatnonzero(lower > upper)]
            raise ConfigError(f"{where}: couplings leave no feasible range for {bad}")

        unknown = set(robot.rest_posture) - set(act)
        if unknown:
            raise ConfigError(f"{where}: rest_posture names joints that are not actuated: {sorted(unknown)}; actuated: {act}")
        qpos0 = model.qpos0.copy()
        rest = np.array([robot.rest_posture.get(n, qpos0[model.jnt_qposadr[i]]) for n, i in zip(act, ids[:n_act])])
        rest = np.clip(rest, lower, upper)

        site_ids = []
        for s in robot.keypoint_sites:
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, s)
            if i < 0:
                have = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, k) for k in range(model.nsite)]
                raise ConfigError(f"{where}: keypoint site '{s}' is not a site of {model_path.name}; sites: {have}")
            site_ids.append(i)

        return cls(
            robot=robot,
            model_path=model_path,
            model=model,
            joint_names=list(act),
            chain_joint_names=chain,
            A=A,
            b=b,
            qpos_adr=np.array([model.jnt_qposadr[i] for i in ids]),
            dof_adr=np.array([model.jnt_dofadr[i] for i in ids]),
            lower=lower,
            upper=upper,
            rest=rest,
            site_ids=np.array(site_ids),
            qpos0=qpos0,
        )

    # --- helpers -------------------------------------------------------------------------------------
    @property
    def n_act(self) -> int:
        return len(self.joint_names)

    def chain_q(self, u: np.ndarray) -> np.ndarray:
        """(..., n_act) actuated -> (..., n_chain) every joint the IK moves."""
        return np.asarray(u) @ self.A.T + self.b

    def qpos(self, u: np.ndarray) -> np.ndarray:
        """The model's full qpos for actuated values `u` (everything else at qpos0)."""
        q = self.qpos0.copy()
        q[self.qpos_adr] = self.chain_q(u)
        return q

    def clip(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.lower, self.upper)

    def sample(self, rng: np.random.Generator, n: int, margin: float = 0.0) -> np.ndarray:
        """(n, n_act) uniform random configurations inside the limits (unlimited joints: +-pi)."""
        lo = np.where(np.isfinite(self.lower), self.lower, -np.pi)
        hi = np.where(np.isfinite(self.upper), self.upper, np.pi)
        span = hi - lo
        return rng.uniform(lo + margin * span, hi - margin * span, size=(n, self.n_act))

    def fk(self, u: np.ndarray, data: Any = None) -> np.ndarray:
        """(n_act,) or (B, n_act) -> (6, 3) or (B, 6, 3) site positions in the model's world frame (MuJoCo)."""
        import mujoco

        u = np.asarray(u, dtype=np.float64)
        data = data if data is not None else mujoco.MjData(self.model)
        batch = u.reshape(-1, self.n_act)
        out = np.empty((len(batch), len(self.site_ids), 3))
        for k, uk in enumerate(batch):
            data.qpos[:] = self.qpos(uk)
            mujoco.mj_kinematics(self.model, data)
            out[k] = data.site_xpos[self.site_ids]
        return out.reshape(*u.shape[:-1], len(self.site_ids), 3)

    def T_scene_from_base(self) -> np.ndarray:
        """Where the scene puts the robot model's world frame (the manifest's base_pos / base_quat)."""
        return _mat_from_pos_quat(np.asarray(self.robot.base_pos, float), np.asarray(self.robot.base_quat, float))

    def T_base_from_camera(self, T_scene_from_cam: np.ndarray) -> np.ndarray:
        """Camera frame (the pipeline's world) -> the robot model's frame, given the camera's pose in the
        scene (for the simulated world: `dppipe.sim.world.Camera().T_mj_from_cam()`)."""
        return np.linalg.inv(self.T_scene_from_base()) @ np.asarray(T_scene_from_cam, dtype=np.float64)


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (..., 3); NaN stays NaN."""
    pts = np.asarray(pts, dtype=np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]


# --- the MuJoCo-native kinematics, batch 1 ----------------------------------------------------------


class MujocoKinematics:
    """Site positions and their Jacobian w.r.t. the actuated joints, from MuJoCo (batch 1)."""

    def __init__(self, kin: RobotKinematics):
        import mujoco

        self.kin = kin
        self._mj = mujoco
        self.data = mujoco.MjData(kin.model)
        self._jacp = np.zeros((3, kin.model.nv))
        self._qpos = kin.qpos0.copy()

    def fk_jac(self, u: np.ndarray, with_jac: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """u (n_act,) -> sites (6, 3), J (6, 3, n_act) = J_q[:, :, chain dofs] @ A."""
        mj, kin, d = self._mj, self.kin, self.data
        self._qpos[kin.qpos_adr] = kin.A @ u + kin.b
        d.qpos[:] = self._qpos
        mj.mj_kinematics(kin.model, d)
        x = d.site_xpos[kin.site_ids].copy()
        if not with_jac:
            return x, None
        mj.mj_comPos(kin.model, d)
        J = np.empty((len(kin.site_ids), 3, kin.n_act))
        for k, s in enumerate(kin.site_ids):
            mj.mj_jacSite(kin.model, d, self._jacp, None, int(s))
            J[k] = self._jacp[:, kin.dof_adr] @ kin.A
        return x, J


# --- the batched torch kinematics, on a pytorch-kinematics Chain --------------------------------------


def build_chain(kin: RobotKinematics, dtype: "torch.dtype | None" = None):
    """A pytorch-kinematics `Chain` of the bodies between the world and the six keypoint sites.

    Each chain joint becomes a revolute/prismatic frame whose origin is the joint anchor (MuJoCo rotates
    a body about `jnt_pos` in its own frame, so the anchor shift is undone in the next frame's offset);
    body offsets are folded into the next frame; each site is a fixed frame. Joint values are `q - qpos0` (MuJoCo's `ref` convention). Joints on the
    path that the IK does not move stay at qpos0, i.e. contribute no motion, and are left out.

    Returns (chain, joint_names in the chain's parameter order, site frame names).
    """
    import pytorch_kinematics as pk
    import torch

    dtype = dtype or torch.float64
    m = kin.model
    import mujoco

    def tf(T: np.ndarray):
        return pk.Transform3d(matrix=torch.tensor(T, dtype=dtype), dtype=dtype)

    def body_name(b: int) -> str:
        return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"

    # the bodies we need: ancestors of the site bodies
    needed: set[int] = set()
    for s in kin.site_ids:
        b = int(m.site_bodyid[s])
        while b > 0 and b not in needed:
            needed.add(b)
            b = int(m.body_parentid[b])
    chain_joint_ids = {int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)) for n in kin.chain_joint_names}

    root = pk.Frame(name="world", link=pk.Link("world"), joint=pk.Joint("world_fixed", dtype=dtype))
    # body -> (the chain frame it rides on, that frame -> body transform). Only joints and sites become
    # frames; fixed offsets are folded into the next frame's offset, which keeps the tree shallow (each
    # tree level is one batched matmul in pytorch-kinematics' FK).
    body_frame: dict[int, tuple[Any, np.ndarray]] = {0: (root, np.eye(4))}
    for b in sorted(needed):  # MuJoCo orders bodies so that parents come first
        parent, rest = body_frame[int(m.body_parentid[b])]
        pending = rest @ _mat_from_pos_quat(m.body_pos[b], m.body_quat[b])
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            jtype = int(m.jnt_type[j])
            jname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
            if j not in chain_joint_ids:
                if jtype in (_FREE, _BALL):
                    raise ConfigError(
                        f"robot '{kin.robot.name}': body '{body_name(b)}' on the path to a keypoint site has a "
                        f"ball/free joint '{jname}'; the IK chain supports hinge and slide joints only"
                    )
                continue  # held at qpos0: no motion
            p = m.jnt_pos[j] if jtype == _HINGE else np.zeros(3)
            frame = pk.Frame(
                name=f"{body_name(b)}/{jname}",
                link=pk.Link(f"{body_name(b)}/{jname}"),
                joint=pk.Joint(
                    jname,
                    offset=tf(pending @ _translation(p)),
                    joint_type="revolute" if jtype == _HINGE else "prismatic",
                    axis=tuple(float(a) for a in m.jnt_axis[j]),
                    dtype=dtype,
                ),
            )
            parent.add_child(frame)
            parent, pending = frame, _translation(-p)
        body_frame[b] = (parent, pending)
    site_frames = []
    for s in kin.site_ids:
        name = "site:" + (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, int(s)) or f"site{s}")
        parent, rest = body_frame[int(m.site_bodyid[s])]
        T_site = rest @ _mat_from_pos_quat(m.site_pos[s], m.site_quat[s])
        frame = pk.Frame(name=name, link=pk.Link(name), joint=pk.Joint(name + "_fixed", offset=tf(T_site), dtype=dtype))
        parent.add_child(frame)
        site_frames.append(name)
    chain = pk.Chain(root, dtype=dtype)
    return chain, list(chain.get_joint_parameter_names()), site_frames


class TorchKinematics:
    """Batched site positions and Jacobians w.r.t. the actuated joints, on pytorch-kinematics."""

    def __init__(self, kin: RobotKinematics, dtype: "torch.dtype | None" = None, device: str = "cpu"):
        import torch

        self.kin = kin
        self.dtype = dtype or torch.float64
        self.device = device
        chain, pk_names, site_frames = build_chain(kin, self.dtype)
        self.chain = chain.to(dtype=self.dtype, device=device)
        self.pk_joint_names = pk_names
        # th = (A u + b)[perm] - qpos0[perm], in the chain's own joint order
        idx = [kin.chain_joint_names.index(n) for n in pk_names]
        t = dict(dtype=self.dtype, device=device)
        self.A = torch.tensor(kin.A[idx], **t)  # (n_pk, n_act)
        self.b = torch.tensor(kin.b[idx] - kin.qpos0[kin.qpos_adr[idx]], **t)  # (n_pk,)
        self.site_idx = torch.tensor([chain.frame_to_idx[n] for n in site_frames], device=device)
        joint_frames = {}
        for name, fi in chain.frame_to_idx.items():
            jn = chain.find_frame(name).joint
            if jn.joint_type != "fixed":
                joint_frames[jn.name] = fi
        self.joint_frame_idx = torch.tensor([joint_frames[n] for n in pk_names], device=device)  # (n_pk,)
        self.axes = torch.stack([chain.find_frame(chain.idx_to_frame[int(fi)]).joint.axis for fi in self.joint_frame_idx]).to(**t)
        self.revolute = torch.tensor(
            [chain.find_frame(chain.idx_to_frame[int(fi)]).joint.joint_type == "revolute" for fi in self.joint_frame_idx],
            device=device,
        )
        # mask[s, j]: joint j moves site s
        mask = torch.zeros(len(site_frames), len(pk_names), **t)
        for s, si in enumerate(self.site_idx.tolist()):
            ancestors = set(chain.parents_indices[si].tolist())
            for j, fi in enumerate(self.joint_frame_idx.tolist()):
                mask[s, j] = float(fi in ancestors)
        self.mask = mask

    def tensor(self, x) -> "torch.Tensor":
        import torch

        return torch.as_tensor(np.array(x) if not isinstance(x, torch.Tensor) else x, dtype=self.dtype, device=self.device)

    def fk_jac(self, u: "torch.Tensor", with_jac: bool = True):
        """u (B, n_act) -> sites (B, 6, 3), J (B, 6, 3, n_act)."""
        import torch

        th = u @ self.A.T + self.b  # (B, n_pk)
        T = self.chain.forward_kinematics_tensor(th)  # (F, B, 4, 4)
        x = T[self.site_idx, :, :3, 3].transpose(0, 1)  # (B, 6, 3)
        if not with_jac:
            return x, None
        Tj = T[self.joint_frame_idx]  # (n_pk, B, 4, 4)
        z = (Tj[:, :, :3, :3] @ self.axes[:, None, :, None]).squeeze(-1).transpose(0, 1)  # (B, n_pk, 3)
        o = Tj[:, :, :3, 3].transpose(0, 1)  # (B, n_pk, 3)
        lv = x[:, :, None, :] - o[:, None, :, :]  # (B, 6, n_pk, 3) lever arms
        z = z[:, None]  # (B, 1, n_pk, 3)
        cross = torch.stack(
            [
                z[..., 1] * lv[..., 2] - z[..., 2] * lv[..., 1],
                z[..., 2] * lv[..., 0] - z[..., 0] * lv[..., 2],
                z[..., 0] * lv[..., 1] - z[..., 1] * lv[..., 0],
            ],
            dim=-1,
        )  # (B, 6, n_pk, 3), written out: torch.cross would first expand z into a copy
        cols = torch.where(self.revolute[None, None, :, None], cross, z) * self.mask[None, :, :, None]
        J = cols.transpose(2, 3) @ self.A  # (B, 6, 3, n_act)
        return x, J
