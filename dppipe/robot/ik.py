"""Position-only damped-least-squares IK on the wrist and five fingertip sites.

One formulation, two solvers. With actuated joints `u` (couplings folded into the Jacobian, see
`dppipe.robot.kinematics`), site weights `w`, targets `x*` and sites `x(u)`, each iteration takes

    e  = w * (x* - x(u))                       (18,)
    J  = w * dx/du = U S Vᵀ                    (18, n_act)
    λ² = ½ eᵀe + λ_min²                        (damping that vanishes at the solution: Sugihara 2011)
    du = (JᵀJ + λ²I)⁻¹ Jᵀe  +  N k (u_rest - u),   N = I - V_r V_rᵀ
    u  = clip(u + step-limited du, lower, upper)

The first term is the damped-least-squares step (computed from the SVD as V S/(S²+λ²) Uᵀe); the
second pulls toward the rest posture inside the null space of J, where V_r are the right singular
vectors with σ > `null_tolerance`·σ_max. A 7-DoF arm under six position targets keeps one free
direction (the elbow swivel): that is where the pull acts. Projecting with the exact null space rather
than the damped projector λ²(JᵀJ + λ²I)⁻¹ keeps the pull from biasing reachable targets (the damped one
leaves a steady error of order λ²k/σ in weakly determined directions). Joint limits are enforced by
projection. The pull still moves the sites to second order, so a solve runs in two phases: with the
pull until the targets are met or the error stalls (a joint limit in the way), then without it.

- `MujocoIK` (MuJoCo `mj_jacSite`, batch 1): the online loop, `solve(targets (6, 3), q_init) -> q`.
- `TorchIK` (pytorch-kinematics, batched): `solve(targets (B, 6, 3), q_init (B, n)) -> (q, residual)`.
- `retarget(keypoints (T, 6, 3), robot, solver=...)`: a whole trajectory, warm-started frame to frame,
  with per-frame residuals and a feasibility report (which frames the robot cannot reach, by how much).

A target site given as NaN (an invalid keypoint) is dropped from that frame's problem; a frame with
no valid site holds the previous solution and reports NaN residuals.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np
from pydantic import Field

from dppipe.errors import ConfigError, StageError
from dppipe.manifest import Frozen
from dppipe.robot.kinematics import MujocoKinematics, RobotKinematics, TorchKinematics

N_SITES = 6


class IKConfig(Frozen):
    """Settings shared by both solvers."""

    damping: float = Field(
        1e-4, gt=0, description="λ_min (metres): the damping floor; λ² = ½|e|² + λ_min² (Sugihara's rule)."
    )
    iterations: int = Field(100, ge=1, description="Iteration cap of the first phase (with the rest pull).")
    polish_iterations: int = Field(
        100, ge=0, description="Iteration cap of the second phase (no rest pull), which removes its drift."
    )
    rest_weight: float = Field(0.5, ge=0, le=1, description="k: null-space pull toward the rest posture per step.")
    null_tolerance: float = Field(
        1e-3, gt=0, lt=1, description="Singular values below this fraction of the largest span the null space."
    )
    tolerance_m: float = Field(1e-5, gt=0, description="Stop once every site is this close to its target...")
    rest_tolerance: float = Field(1e-4, gt=0, description="...and the rest pull's null-space step is below this (rad).")
    stall_m: float = Field(1e-7, gt=0, description="An iteration that improves the worst site by less stalls.")
    stall_iterations: int = Field(
        10, ge=1, description="After this many stalled iterations: end the first phase, or stop in the second."
    )
    max_step: float = Field(0.3, gt=0, description="Largest joint change per iteration (rad or m).")
    site_weights: tuple[float, float, float, float, float, float] = Field(
        (1.0, 1.0, 1.0, 1.0, 1.0, 1.0), description="Weights of [wrist, thumb, index, middle, ring, pinky]."
    )
    reach_tolerance_m: float = Field(
        0.01, gt=0, description="A frame is reachable when every valid site ends within this distance."
    )
    restarts: int = Field(
        8, ge=0, description="Random restarts for a cold start (a trajectory's first frame) or a lost track."
    )
    recover: bool = Field(
        True, description="retarget: when a warm-started frame misses reach_tolerance, retry it with restarts."
    )
    seed: int = Field(0, description="Seed of the restart configurations.")


def _resolve(robot: RobotKinematics | str | Path) -> RobotKinematics:
    return robot if isinstance(robot, RobotKinematics) else RobotKinematics.load(robot)


def _check_targets(targets: np.ndarray, shape: tuple, what: str) -> np.ndarray:
    t = np.asarray(targets, dtype=np.float64)
    if t.shape[-2:] != (N_SITES, 3) or t.ndim != len(shape):
        raise ConfigError(f"{what}: expected keypoints of shape {shape}, got {t.shape}")
    return t


# --- MuJoCo-native, batch 1 ---------------------------------------------------------------------------


class MujocoIK:
    """DLS IK on MuJoCo's site Jacobians, one target set at a time (the online loop).

    `solve(targets (6, 3), q_init (n_act,) | None) -> q (n_act,)`; after a call, `last_residual` (6,)
    holds each site's distance to its target (m, NaN for a dropped site) and `last_iterations` the
    iterations used. `q_init=None` starts from the rest posture.
    """

    def __init__(self, robot: RobotKinematics | str | Path, config: IKConfig | None = None):
        self.kin = _resolve(robot)
        self.config = config or IKConfig()
        self._mk = MujocoKinematics(self.kin)
        self._w = np.asarray(self.config.site_weights, dtype=np.float64)
        self.last_residual = np.full(N_SITES, np.nan)
        self.last_iterations = 0

    @property
    def joint_names(self) -> list[str]:
        return self.kin.joint_names

    def fk(self, q: np.ndarray) -> np.ndarray:
        """(n_act,) -> (6, 3) site positions."""
        return self._mk.fk_jac(np.asarray(q, dtype=np.float64), with_jac=False)[0]

    def solve(self, targets: np.ndarray, q_init: np.ndarray | None = None) -> np.ndarray:
        cfg, kin = self.config, self.kin
        x_star = _check_targets(targets, (N_SITES, 3), "MujocoIK.solve")
        valid = np.isfinite(x_star).all(axis=1)
        u = kin.clip(np.array(kin.rest if q_init is None else q_init, dtype=np.float64))
        if not valid.any():
            self.last_residual, self.last_iterations = np.full(N_SITES, np.nan), 0
            return u
        w = (self._w * valid)[:, None]  # (6, 1)
        x_star = np.where(valid[:, None], x_star, 0.0)
        lam_min2 = cfg.damping**2
        pull_on, best, stall, it = cfg.rest_weight > 0, np.inf, 0, 0
        for it in range(1, cfg.iterations + cfg.polish_iterations + 1):
            x, J = self._mk.fk_jac(u)
            d = x_star - x
            err = float(np.max(np.linalg.norm(d, axis=1)[valid]))
            e = (w * d).reshape(-1)  # (18,)
            Jw = (w[:, :, None] * J).reshape(-1, kin.n_act)  # (18, n)
            Us, s, Vh = np.linalg.svd(Jw, full_matrices=False)  # (18, r), (r,), (r, n)
            lam2 = 0.5 * float(e @ e) + lam_min2
            # active set: a joint at a limit that the step pushes further out is frozen for this step
            du0 = Vh.T @ (s / (s * s + lam2) * (Us.T @ e))
            blocked = ((u <= kin.lower + 1e-9) & (du0 < 0)) | ((u >= kin.upper - 1e-9) & (du0 > 0))
            if blocked.any():
                Us, s, Vh = np.linalg.svd(Jw * ~blocked, full_matrices=False)
            null_pull = 0.0
            if pull_on:
                Vr = Vh[s > cfg.null_tolerance * s[0]]
                pull = cfg.rest_weight * (kin.rest - u) * ~blocked
                null_pull = pull - Vr.T @ (Vr @ pull)
            du = Vh.T @ (s / (s * s + lam2) * (Us.T @ e)) + null_pull
            big = np.max(np.abs(du))
            if big > cfg.max_step:
                du *= cfg.max_step / big
            u_new = kin.clip(u + du)
            met = err < cfg.tolerance_m
            if met and (not pull_on or np.max(np.abs(u_new - u)) < cfg.rest_tolerance):
                it -= 1  # targets met and the pull has settled (or a joint limit stops it)
                break
            best, stall = (err, 0) if (met or err < best - cfg.stall_m) else (best, stall + 1)
            if pull_on and (stall >= cfg.stall_iterations or it > cfg.iterations):
                pull_on, best, stall = False, err, 0  # second phase: no pull; redo this step without it
                du = Vh.T @ (s / (s * s + lam2) * (Us.T @ e))
                big = np.max(np.abs(du))
                if big > cfg.max_step:
                    du *= cfg.max_step / big
                u_new = kin.clip(u + du)
            elif not pull_on and stall >= cfg.stall_iterations:
                it -= 1
                break
            u = u_new
        x = self.fk(u)
        self.last_residual = np.where(valid, np.linalg.norm(x_star - x, axis=1), np.nan)
        self.last_iterations = it
        return u


# --- batched, on pytorch-kinematics --------------------------------------------------------------------


class TorchIK:
    """The same DLS iteration on B target sets at once (offline retargeting of whole datasets)."""

    def __init__(
        self,
        robot: RobotKinematics | str | Path,
        config: IKConfig | None = None,
        dtype: Any = None,
        device: str = "cpu",
    ):
        import torch

        self.kin = _resolve(robot)
        self.config = config or IKConfig()
        self.tk = TorchKinematics(self.kin, dtype=dtype or torch.float64, device=device)
        t = dict(dtype=self.tk.dtype, device=device)
        self._lo = torch.tensor(self.kin.lower, **t)
        self._hi = torch.tensor(self.kin.upper, **t)
        self._rest = torch.tensor(self.kin.rest, **t)
        self._w = torch.tensor(self.config.site_weights, **t)

    @property
    def joint_names(self) -> list[str]:
        return self.kin.joint_names

    def fk(self, q: np.ndarray) -> np.ndarray:
        """(B, n_act) -> (B, 6, 3)."""
        import torch

        with torch.no_grad():
            return self.tk.fk_jac(self.tk.tensor(np.atleast_2d(q)), with_jac=False)[0].cpu().numpy()

    def solve(self, targets: np.ndarray, q_init: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """targets (B, 6, 3), q_init (B, n_act) or None (rest) -> q (B, n_act), residual (B, 6) metres."""
        import torch

        x_np = _check_targets(targets, (None, N_SITES, 3), "TorchIK.solve")
        B, n = len(x_np), self.kin.n_act
        if q_init is None:
            q_init = np.broadcast_to(self.kin.rest, (B, n))
        q_init = np.asarray(q_init, dtype=np.float64)
        if q_init.shape != (B, n):
            raise ConfigError(f"TorchIK.solve: q_init has shape {q_init.shape}, expected {(B, n)}")
        with torch.no_grad():
            u, res = self._solve(self.tk.tensor(x_np), self.tk.tensor(q_init))
        return u.cpu().numpy(), res.cpu().numpy()

    def _solve(self, x_star, u):
        import torch

        cfg, n = self.config, self.kin.n_act
        valid = torch.isfinite(x_star).all(dim=-1)  # (B, 6)
        x_star = torch.where(valid[..., None], x_star, torch.zeros_like(x_star))
        w = (self._w * valid)[..., None]  # (B, 6, 1)
        lam_min2 = cfg.damping**2
        B = len(u)
        active = valid.any(dim=1)  # (B,) rows still iterating
        pull_on = active & (cfg.rest_weight > 0)
        best = torch.full((B,), float("inf"), dtype=u.dtype, device=u.device)
        stall = torch.zeros(B, dtype=torch.long, device=u.device)
        for it in range(1, cfg.iterations + cfg.polish_iterations + 1):
            x, J = self.tk.fk_jac(u)  # (B, 6, 3), (B, 6, 3, n)
            d = x_star - x
            err = torch.where(valid, d.norm(dim=-1), torch.zeros_like(d[..., 0])).amax(dim=1)  # (B,)
            e = (w * d).reshape(B, -1)  # (B, 18)
            Jw = (w[..., None] * J).reshape(B, -1, n)  # (B, 18, n)
            Us, s, Vh = torch.linalg.svd(Jw, full_matrices=False)  # (B, 18, r), (B, r), (B, r, n)
            lam2 = 0.5 * (e * e).sum(dim=1, keepdim=True) + lam_min2  # (B, 1)
            # active set: a joint at a limit that the step pushes further out is frozen for this step
            coef = s / (s * s + lam2) * (Us.transpose(1, 2) @ e[..., None]).squeeze(-1)  # (B, r)
            du0 = (Vh.transpose(1, 2) @ coef[..., None]).squeeze(-1)  # (B, n)
            blocked = ((u <= self._lo + 1e-9) & (du0 < 0)) | ((u >= self._hi - 1e-9) & (du0 > 0))  # (B, n)
            if bool(blocked.any()):
                Us, s, Vh = torch.linalg.svd(Jw * ~blocked[:, None, :], full_matrices=False)
            keep = (s > cfg.null_tolerance * s[:, :1]).to(u.dtype)  # (B, r)
            pull = cfg.rest_weight * (self._rest - u) * pull_on[:, None] * ~blocked  # (B, n)
            proj = (Vh @ pull[..., None]).squeeze(-1) * keep  # (B, r)
            null_pull = pull - (Vh.transpose(1, 2) @ proj[..., None]).squeeze(-1)  # (B, n)
            coef = s / (s * s + lam2) * (Us.transpose(1, 2) @ e[..., None]).squeeze(-1)  # (B, r)
            du_task = (Vh.transpose(1, 2) @ coef[..., None]).squeeze(-1)  # (B, n)

            def step(du):
                big = du.abs().amax(dim=1, keepdim=True).clamp(min=cfg.max_step) / cfg.max_step
                return torch.maximum(torch.minimum(u + du / big, self._hi), self._lo)

            u_new = step(du_task + null_pull)
            met = err < cfg.tolerance_m
            settled = ~pull_on | ((u_new - u).abs().amax(dim=1) < cfg.rest_tolerance)
            active = active & ~(met & settled)
            improved = met | (err < best - cfg.stall_m)
            best = torch.where(improved, err, best)
            stall = torch.where(improved, torch.zeros_like(stall), stall + 1)
            end_pull = pull_on & ((stall >= cfg.stall_iterations) | (it > cfg.iterations))
            active = active & ~(~pull_on & (stall >= cfg.stall_iterations))
            pull_on = pull_on & ~end_pull
            best = torch.where(end_pull, err, best)
            stall = torch.where(end_pull, torch.zeros_like(stall), stall)
            if bool(end_pull.any()):
                u_new = torch.where(end_pull[:, None], step(du_task), u_new)
            if not bool(active.any()):
                break
            u = torch.where(active[:, None], u_new, u)
        x, _ = self.tk.fk_jac(u, with_jac=False)
        res = torch.where(valid, (x_star - x).norm(dim=-1), torch.full_like(x[..., 0], float("nan")))
        return u, res


# --- whole trajectories -------------------------------------------------------------------------------


@dataclasses.dataclass
class RetargetResult:
    q: np.ndarray  # (T, n_act) float32 actuated joint trajectory
    residuals: np.ndarray  # (T, 6) float32 metres; NaN where the keypoint was invalid
    reachable: np.ndarray  # (T,) bool
    joint_names: list[str]
    feasibility: dict[str, Any]


def feasibility_report(residuals: np.ndarray, reach_tolerance_m: float) -> dict[str, Any]:
    """Which frames the robot cannot reach, and by how much (residuals (T, 6) metres, NaN = no target)."""
    res = np.asarray(residuals, dtype=np.float64)
    T = len(res)
    has = np.isfinite(res).any(axis=1)
    worst = np.where(has, np.nanmax(np.where(np.isfinite(res), res, -np.inf), axis=1), np.nan) if T else res[:, 0]
    reach = has & (worst <= reach_tolerance_m)
    bad = has & ~reach
    segments = []
    t = 0
    while t < T:
        if bad[t]:
            s = t
            while t < T and bad[t]:
                t += 1
            seg = res[s:t]
            segments.append(
                {
                    "start": int(s),
                    "stop": int(t),
                    "max_mm": round(float(np.nanmax(seg)) * 1e3, 3),
                    "worst_site": int(np.nanargmax(np.nanmax(np.where(np.isfinite(seg), seg, -np.inf), axis=0))),
                }
            )
        else:
            t += 1
    flat = res[np.isfinite(res)]
    sites = ["wrist", "thumb", "index", "middle", "ring", "pinky"]
    per_site = {}
    for k, name in enumerate(sites):
        col = res[:, k][np.isfinite(res[:, k])]
        per_site[name] = (
            {"median_mm": round(float(np.median(col)) * 1e3, 3), "max_mm": round(float(col.max()) * 1e3, 3)}
            if len(col)
            else None
        )
    return {
        "n_frames": int(T),
        "n_with_targets": int(has.sum()),
        "n_reachable": int(reach.sum()),
        "reachable_fraction": float(reach.sum() / has.sum()) if has.any() else 0.0,
        "reach_tolerance_mm": reach_tolerance_m * 1e3,
        "residual_median_mm": round(float(np.median(flat)) * 1e3, 3) if len(flat) else None,
        "residual_p95_mm": round(float(np.percentile(flat, 95)) * 1e3, 3) if len(flat) else None,
        "residual_max_mm": round(float(flat.max()) * 1e3, 3) if len(flat) else None,
        "per_site": per_site,
        "unreachable_segments": segments,
    }


def _residual(ik: "MujocoIK | TorchIK", target: np.ndarray, q: np.ndarray) -> np.ndarray:
    x = ik.fk(q).reshape(N_SITES, 3)
    return np.linalg.norm(target - x, axis=1)  # NaN where the target is NaN


def _cold_start(ik: "MujocoIK | TorchIK", target: np.ndarray, cfg: IKConfig, warm: np.ndarray | None = None) -> np.ndarray:
    """Best of `warm` (if given), the rest posture and `restarts` random configurations for one target
    set; `warm` wins unless another seed beats its worst site by more than a millimetre (continuity)."""
    kin = ik.kin
    rng = np.random.default_rng(cfg.seed)
    seeds = [kin.rest[None], kin.sample(rng, cfg.restarts, margin=0.05)]
    if warm is not None:
        seeds.insert(0, np.asarray(warm, dtype=np.float64)[None])
    seeds = np.concatenate(seeds)  # (S, n)
    if isinstance(ik, TorchIK):
        q, res = ik.solve(np.broadcast_to(target, (len(seeds), N_SITES, 3)), seeds)
    else:
        q, res = np.empty_like(seeds), np.empty((len(seeds), N_SITES))
        for k, s in enumerate(seeds):
            q[k], res[k] = ik.solve(target, s), ik.last_residual
    score = np.nanmax(np.where(np.isfinite(res), res, -np.inf), axis=1)
    best = int(np.argmin(score))
    if warm is not None and score[0] <= score[best] + 1e-3:
        best = 0
    return q[best]


def retarget(
    keypoints: np.ndarray,
    robot: RobotKinematics | str | Path,
    solver: Literal["mujoco", "torch"] = "torch",
    config: IKConfig | None = None,
    q_init: np.ndarray | None = None,
    chunks: int | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> RetargetResult:
    """Map a (T, 6, 3) keypoint trajectory (the robot model's world frame) onto the robot's actuated joints.

    Frames are solved in order, each warm-started from the previous solution. The first frame starts
    from `q_init`, or, when None, from the best of the rest posture and `config.restarts` random
    configurations. With `solver="torch"` the trajectory is cut into `chunks` contiguous pieces (default:
    about 16 frames each) solved side by side in one batch, each piece cold-started at its first frame
    and warm-started within; `solver="mujoco"` walks the whole trajectory at batch 1.
    """
    cfg = config or IKConfig()
    kp = _check_targets(keypoints, (None, N_SITES, 3), "retarget")
    T = len(kp)
    if solver == "mujoco":
        ik: MujocoIK | TorchIK = MujocoIK(robot, cfg)
    elif solver == "torch":
        ik = TorchIK(robot, cfg)
    else:
        raise ConfigError(f"retarget: unknown solver '{solver}'; choose 'mujoco' or 'torch'")
    kin = ik.kin
    n = kin.n_act
    q = np.zeros((T, n))
    res = np.full((T, N_SITES), np.nan)
    if T == 0:
        return RetargetResult(q.astype(np.float32), res.astype(np.float32), np.zeros(0, bool), kin.joint_names,
                              feasibility_report(res, cfg.reach_tolerance_m))
    has = np.isfinite(kp).all(axis=2).any(axis=1)  # (T,) any valid site

    if solver == "mujoco":
        prev = None if q_init is None else kin.clip(np.asarray(q_init, dtype=np.float64))
        for t in range(T):
            if not has[t]:
                q[t] = kin.rest if prev is None else prev
                continue
            if prev is None:
                q[t] = _cold_start(ik, kp[t], cfg)
                res[t] = _residual(ik, kp[t], q[t])
            else:
                q[t] = ik.solve(kp[t], prev)
                res[t] = ik.last_residual
                if cfg.recover and np.nanmax(res[t]) > cfg.reach_tolerance_m:
                    q[t] = _cold_start(ik, kp[t], cfg, warm=prev)
                    res[t] = _residual(ik, kp[t], q[t])
            prev = q[t]
            if progress is not None and (t % 50 == 0 or t == T - 1):
                progress((t + 1) / T, f"ik frame {t + 1}/{T}")
        if has.any() and q_init is None:  # frames before the first target hold its solution
            q[: int(np.argmax(has))] = q[int(np.argmax(has))]
    else:
        n_chunks = max(1, min(T, chunks if chunks is not None else -(-T // 16)))
        bounds = np.linspace(0, T, n_chunks + 1).round().astype(int)
        starts, length = bounds[:-1], int(np.max(np.diff(bounds)))
        prev = np.zeros((n_chunks, n))
        seeded = np.zeros(n_chunks, bool)
        if q_init is not None:
            prev[0], seeded[0] = kin.clip(np.asarray(q_init, dtype=np.float64)), True
        last_start = prev[0].copy() if seeded[0] else None
        for step in range(length):
            t_idx = starts + step
            live = t_idx < bounds[1:]
            # a chunk's first valid frame: seeded from the previous chunk's start (the closest earlier
            # solution there is), the rest posture and random restarts
            for c in np.flatnonzero(live & ~seeded):
                t = t_idx[c]
                if has[t]:
                    prev[c], seeded[c] = _cold_start(ik, kp[t], cfg, warm=last_start), True
                    last_start = prev[c].copy()
            rows = np.flatnonzero(live & seeded & has[np.minimum(t_idx, T - 1)])
            if len(rows):
                qs, rs = ik.solve(kp[t_idx[rows]], prev[rows])
                if cfg.recover:
                    for r in np.flatnonzero(np.nanmax(rs, axis=1) > cfg.reach_tolerance_m):
                        qs[r] = _cold_start(ik, kp[t_idx[rows[r]]], cfg, warm=prev[rows[r]])
                        rs[r] = _residual(ik, kp[t_idx[rows[r]]], qs[r])
                prev[rows] = qs
                res[t_idx[rows]] = rs
            for c in np.flatnonzero(live):
                q[t_idx[c]] = prev[c] if seeded[c] else kin.rest
            if progress is not None:
                progress((step + 1) / length, f"ik step {step + 1}/{length} ({n_chunks} chunks)")
        # frames before a chunk's first valid frame hold that frame's solution
        for c in range(n_chunks):
            valid_t = [t for t in range(bounds[c], bounds[c + 1]) if has[t]]
            if valid_t:
                q[bounds[c] : valid_t[0]] = q[valid_t[0]]
    report = feasibility_report(res, cfg.reach_tolerance_m)
    worst = np.nanmax(np.where(np.isfinite(res), res, -np.inf), axis=1)
    reachable = has & (worst <= cfg.reach_tolerance_m)
    if not np.isfinite(q).all():
        raise StageError("retarget: the IK produced non-finite joint values")
    return RetargetResult(q.astype(np.float32), res.astype(np.float32), reachable, list(kin.joint_names), report)
