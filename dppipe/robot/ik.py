"""Position-only damped-least-squares IK on the wrist and five fingertip sites.

One formulation, two solvers. With actuated joints `u` (couplings folded into the Jacobian, see
`dppipe.robot.kinematics`), site weights `w`, targets `x*` and sites `x(u)`, each iteration takes

    e  = w * (x* - x(u))                       (18,)
    J  = w * dx/du                             (18, n_act), H = JᵀJ
    λ² = ½ eᵀe + λ_min²                        (damping that vanishes at the solution: Sugihara 2011)
    du = (H + λ²I)⁻¹ Jᵀe  +  N k (u_rest - u),   N = μ²(H + μ²I)⁻¹,  μ = null_tolerance·‖J‖_F
    u  = clip(u + step-limited du, lower, upper)

The first term is the damped-least-squares step; the second pulls toward the rest posture inside the
null space of J: N weighs each right-singular direction by μ²/(σ² + μ²), ≈ 1 where J is (near)
singular and ≈ 0 where the targets determine the posture. A 7-DoF arm under six position targets
keeps one free direction (the elbow swivel): that is where the pull acts. μ is kept far below the
task's singular values, unlike the task damping λ: the damped projector λ²(H + λ²I)⁻¹ would leave a
steady error of order λ²k/σ in weakly determined directions. Joint limits: a joint at a limit that the
step pushes further out is frozen for that step (its column of J and its pull are dropped), then the
result is clipped. The pull still moves the sites to second order, so a solve runs in two phases: with
the pull until the targets are met and the pull has settled, or the error stalls (a joint limit in
the way), then without it until the targets are met or the error stalls again.

Both solvers run exactly this iteration and stopping logic, so they agree to round-off (tested).

- `MujocoIK` (MuJoCo `mj_jacSite`, batch 1): the online loop, `solve(targets (6, 3), q_init) -> q`.
- `TorchIK` (pytorch-kinematics, batched): `solve(targets (B, 6, 3), q_init (B, n)) -> (q, residual)`.
- `retarget(keypoints (T, 6, 3), robot, solver=...)`: a whole trajectory, warm-started frame to frame,
  with per-frame residuals and a feasibility report (which frames the robot cannot reach, by how much,
  and why: for each unreachable frame the wrist is solved alone, which tells a target outside the arm's
  workspace from a hand shape the robot hand cannot take).

Human keypoints are read directly as robot targets (the paper: "a trajectory predicted from human data
is directly interpretable as a robot target"; no scaling, no retargeting model). Where the robot hand's
geometry differs from the human's (on the simulated robot: fingers 17 mm apart with no abduction, a
2-DoF thumb), no configuration matches all six keypoints and the least-squares solution spreads the
error over the sites; that is the embodiment gap, reported, not hidden by a looser tolerance.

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
from dppipe.robot.kinematics import MujocoKinematics, RobotKinematics, TorchKinematics, transform_points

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
        1e-4, gt=0, lt=1, description="μ/‖J‖_F of the null-space projector: directions with σ below μ are free."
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
        True, description="retarget: retry a warm-started frame with restarts when it looks like a lost track: it "
        "misses reach_tolerance, and by more than lost_m or by reach_tolerance more than the last frame that "
        "missed by less than lost_m."
    )
    lost_m: float = Field(
        0.05, gt=0, description="recover: a miss beyond this is always retried (and does not become the reference)."
    )
    diagnose: bool = Field(
        True, description="retarget: for each unreachable frame, solve the wrist alone to tell the arm's reach "
        "(the wrist cannot get there) from the hand's shape (it can, the fingertips cannot)."
    )
    seed: int = Field(0, description="Seed of the restart configurations.")


def _resolve(robot: RobotKinematics | str | Path) -> RobotKinematics:
    return robot if isinstance(robot, RobotKinematics) else RobotKinematics.load(robot)


def _check_targets(targets: np.ndarray, shape: tuple, what: str) -> np.ndarray:
    t = np.asarray(targets, dtype=np.float64)
    if t.shape[-2:] != (N_SITES, 3) or t.ndim != len(shape):
        raise ConfigError(f"{what}: expected keypoints of shape {shape}, got {t.shape}")
    return t


# --- one iteration's step (numpy, batch 1; the torch twin is TorchIK._step) ------------------------------


def _np_step(Jw: np.ndarray, e: np.ndarray, u: np.ndarray, kin: RobotKinematics, cfg: "IKConfig", pull_on: bool):
    """The DLS step and the null-space rest pull for J (18, n), e (18,) at u (n,)."""
    n = len(u)
    eye = np.eye(n)
    lam2 = 0.5 * float(e @ e) + cfg.damping**2
    du = np.linalg.solve(Jw.T @ Jw + lam2 * eye, Jw.T @ e)
    blocked = ((u <= kin.lower + 1e-9) & (du < 0)) | ((u >= kin.upper - 1e-9) & (du > 0))
    if blocked.any():  # freeze joints pushed past their limits for this step
        Jw = Jw * ~blocked
        du = np.linalg.solve(Jw.T @ Jw + lam2 * eye, Jw.T @ e)
    if not pull_on:
        return du, np.zeros(n)
    H = Jw.T @ Jw
    mu2 = cfg.null_tolerance**2 * max(float(np.trace(H)), 1e-300)
    pull = cfg.rest_weight * (kin.rest - u) * ~blocked
    return du, mu2 * np.linalg.solve(H + mu2 * eye, pull)


def _np_limit(du: np.ndarray, max_step: float) -> np.ndarray:
    big = float(np.max(np.abs(du)))
    return du * (max_step / big) if big > max_step else du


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
        self.last_offset = np.full((N_SITES, 3), np.nan)  # per site: target - FK of the last solution (m)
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
            self.last_offset = np.full((N_SITES, 3), np.nan)
            return u
        w = (self._w * valid)[:, None]  # (6, 1)
        x_star = np.where(valid[:, None], x_star, 0.0)
        pull_on, best, stall, it = cfg.rest_weight > 0, np.inf, 0, 0
        for it in range(1, cfg.iterations + cfg.polish_iterations + 1):
            x, J = self._mk.fk_jac(u)
            d = x_star - x
            err = float(np.max(np.linalg.norm(d, axis=1)[valid]))
            e = (w * d).reshape(-1)  # (18,)
            Jw = (w[:, :, None] * J).reshape(-1, kin.n_act)  # (18, n)
            du_task, null_pull = _np_step(Jw, e, u, kin, cfg, pull_on)
            du = _np_limit(du_task + null_pull, cfg.max_step)
            u_new = kin.clip(u + du)
            met = err < cfg.tolerance_m
            if met and (not pull_on or np.max(np.abs(u_new - u)) < cfg.rest_tolerance):
                it -= 1  # targets met and the pull has settled (or a joint limit stops it)
                break
            best, stall = (err, 0) if (met or err < best - cfg.stall_m) else (best, stall + 1)
            if pull_on and (stall >= cfg.stall_iterations or it > cfg.iterations):
                pull_on, best, stall = False, err, 0  # second phase: no pull; redo this step without it
                u_new = kin.clip(u + _np_limit(du_task, cfg.max_step))
            elif not pull_on and stall >= cfg.stall_iterations:
                it -= 1
                break
            u = u_new
        x = self.fk(u)
        self.last_residual = np.where(valid, np.linalg.norm(x_star - x, axis=1), np.nan)
        self.last_offset = np.where(valid[:, None], x_star - x, np.nan)  # (6, 3) target - FK(solution)
        self.last_iterations = it
        return u


# --- batched, on pytorch-kinematics --------------------------------------------------------------------


class TorchIK:
    """The same DLS iteration on B target sets at once (offline retargeting of whole datasets)."""

    SMALL_BATCH = 64  # below this many rows a solve runs with one intra-op thread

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
        # Small batches are a few hundred tiny ops per iteration: intra-op threads only add
        # synchronisation (30x slower on a loaded 2-core machine), so they run single-threaded.
        threads = torch.get_num_threads()
        small = B < self.SMALL_BATCH and threads > 1 and self.tk.device == "cpu"
        try:
            if small:
                torch.set_num_threads(1)
            with torch.no_grad():
                u, res = self._solve(self.tk.tensor(x_np), self.tk.tensor(q_init))
        finally:
            if small:
                torch.set_num_threads(threads)
        return u.cpu().numpy(), res.cpu().numpy()

    def _step(self, Jw, e, u, pull_on):
        """The twin of `_np_step` on a batch: Jw (b, 18, n), e (b, 18), u (b, n), pull_on (b,)."""
        import torch

        cfg = self.config
        eye = torch.eye(u.shape[1], dtype=u.dtype, device=u.device)
        lam2 = (0.5 * (e * e).sum(dim=1) + cfg.damping**2)[:, None, None]  # (b, 1, 1)
        Jt = Jw.transpose(1, 2)  # (b, n, 18)
        du = torch.linalg.solve(Jt @ Jw + lam2 * eye, (Jt @ e[..., None]).squeeze(-1))  # (b, n)
        blocked = ((u <= self._lo + 1e-9) & (du < 0)) | ((u >= self._hi - 1e-9) & (du > 0))  # (b, n)
        if bool(blocked.any()):
            Jw = Jw * ~blocked[:, None, :]
            Jt = Jw.transpose(1, 2)
            du_b = torch.linalg.solve(Jt @ Jw + lam2 * eye, (Jt @ e[..., None]).squeeze(-1))
            du = torch.where(blocked.any(dim=1, keepdim=True), du_b, du)
        H = Jt @ Jw  # (b, n, n)
        mu2 = (cfg.null_tolerance**2 * H.diagonal(dim1=1, dim2=2).sum(dim=1).clamp(min=1e-300))[:, None, None]
        pull = cfg.rest_weight * (self._rest - u) * ~blocked * pull_on[:, None]  # (b, n)
        null_pull = mu2[:, :, 0] * torch.linalg.solve(H + mu2 * eye, pull)  # (b, n)
        return du, null_pull

    def _limit(self, du):
        big = du.abs().amax(dim=1, keepdim=True).clamp(min=self.config.max_step) / self.config.max_step
        return du / big

    def _solve(self, x_star, u):
        """Iterate the rows that are still active only (the batch shrinks as rows converge)."""
        import torch

        cfg, n = self.config, self.kin.n_act
        B = len(u)
        valid = torch.isfinite(x_star).all(dim=-1)  # (B, 6)
        x_star = torch.where(valid[..., None], x_star, torch.zeros_like(x_star))
        w_all = (self._w * valid)[..., None]  # (B, 6, 1)
        u = torch.maximum(torch.minimum(u, self._hi), self._lo).clone()
        active = valid.any(dim=1)  # (B,) rows still iterating
        pull_on = active & (cfg.rest_weight > 0)
        best = torch.full((B,), float("inf"), dtype=u.dtype, device=u.device)
        stall = torch.zeros(B, dtype=torch.long, device=u.device)
        for it in range(1, cfg.iterations + cfg.polish_iterations + 1):
            idx = torch.nonzero(active).squeeze(1)
            if len(idx) == 0:
                break
            ua, pa, va, wa = u[idx], pull_on[idx], valid[idx], w_all[idx]
            x, J = self.tk.fk_jac(ua)  # (b, 6, 3), (b, 6, 3, n)
            d = x_star[idx] - x
            err = torch.where(va, d.norm(dim=-1), torch.zeros_like(d[..., 0])).amax(dim=1)  # (b,)
            e = (wa * d).reshape(len(idx), -1)  # (b, 18)
            Jw = (wa[..., None] * J).reshape(len(idx), -1, n)  # (b, 18, n)
            du_task, null_pull = self._step(Jw, e, ua, pa)
            u_new = torch.maximum(torch.minimum(ua + self._limit(du_task + null_pull), self._hi), self._lo)
            met = err < cfg.tolerance_m
            settled = ~pa | ((u_new - ua).abs().amax(dim=1) < cfg.rest_tolerance)
            done = met & settled
            improved = met | (err < best[idx] - cfg.stall_m)
            b_new = torch.where(improved, err, best[idx])
            s_new = torch.where(improved, torch.zeros_like(stall[idx]), stall[idx] + 1)
            end_pull = ~done & pa & ((s_new >= cfg.stall_iterations) | (it > cfg.iterations))
            done = done | (~pa & (s_new >= cfg.stall_iterations))
            if bool(end_pull.any()):  # second phase: no pull; redo this step without it
                u_new = torch.where(
                    end_pull[:, None],
                    torch.maximum(torch.minimum(ua + self._limit(du_task), self._hi), self._lo),
                    u_new,
                )
                b_new = torch.where(end_pull, err, b_new)
                s_new = torch.where(end_pull, torch.zeros_like(s_new), s_new)
            u[idx] = torch.where(done[:, None], ua, u_new)
            pull_on[idx] = pa & ~end_pull
            best[idx], stall[idx] = b_new, s_new
            active[idx] = ~done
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
    arm_reachable: np.ndarray | None = None  # (T,) bool: the wrist alone is within reach_tolerance (diagnose)


REPORT_TOLERANCES_MM = (10, 20, 30)


def feasibility_report(residuals: np.ndarray, reach_tolerance_m: float,
                       arm_reachable: np.ndarray | None = None) -> dict[str, Any]:
    """Which frames the robot cannot reach, and by how much (residuals (T, 6) metres, NaN = no target).

    With `arm_reachable` (T,) (the wrist alone reaches its target, from `retarget(diagnose=True)`), every
    unreachable frame gets a cause: `arm` (the wrist cannot get there: the arm's workspace, where the
    robot stands) or `hand` (it can, but the fingertips cannot match the human hand's shape: the
    embodiment gap), and the report counts both."""
    res = np.asarray(residuals, dtype=np.float64)
    T = len(res)
    has = np.isfinite(res).any(axis=1)
    worst = np.where(has, np.nanmax(np.where(np.isfinite(res), res, -np.inf), axis=1), np.nan) if T else res[:, 0]
    reach = has & (worst <= reach_tolerance_m)
    bad = has & ~reach
    arm = None if arm_reachable is None else np.asarray(arm_reachable, bool)
    if arm is not None:
        if arm.shape != (T,):
            raise ConfigError(f"feasibility_report: arm_reachable has shape {arm.shape}, expected ({T},)")
        arm = arm | ~has
    segments = []
    t = 0
    while t < T:
        if bad[t]:
            s = t
            while t < T and bad[t]:
                t += 1
            seg = res[s:t]
            entry = {
                "start": int(s),
                "stop": int(t),
                "max_mm": round(float(np.nanmax(seg)) * 1e3, 3),
                "worst_site": int(np.nanargmax(np.nanmax(np.where(np.isfinite(seg), seg, -np.inf), axis=0))),
            }
            if arm is not None:
                entry["cause"] = "arm" if not arm[s:t].all() else "hand"
            segments.append(entry)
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
    rep = {
        "n_frames": int(T),
        "n_with_targets": int(has.sum()),
        "n_reachable": int(reach.sum()),
        "reachable_fraction": float(reach.sum() / has.sum()) if has.any() else 0.0,
        "reach_tolerance_mm": reach_tolerance_m * 1e3,
        "reachable_fraction_at_mm": {
            str(mm): float((has & (worst <= mm * 1e-3)).sum() / has.sum()) if has.any() else 0.0
            for mm in REPORT_TOLERANCES_MM
        },
        "residual_median_mm": round(float(np.median(flat)) * 1e3, 3) if len(flat) else None,
        "residual_p95_mm": round(float(np.percentile(flat, 95)) * 1e3, 3) if len(flat) else None,
        "residual_max_mm": round(float(flat.max()) * 1e3, 3) if len(flat) else None,
        "per_site": per_site,
        "unreachable_segments": segments,
    }
    if arm is not None:
        out_arm = has & ~arm
        n = max(int(has.sum()), 1)
        rep.update(
            {
                "arm_reachable_fraction": float((has & arm).sum() / n) if has.any() else 0.0,
                "n_out_of_arm_reach": int(out_arm.sum()),
                "n_hand_shape_limited": int((bad & arm).sum()),
            }
        )
    return rep


def _residual(ik: "MujocoIK | TorchIK", target: np.ndarray, q: np.ndarray) -> np.ndarray:
    x = ik.fk(q).reshape(N_SITES, 3)
    return np.linalg.norm(target - x, axis=1)  # NaN where the target is NaN


def _cold_start(ik: "MujocoIK | TorchIK", target: np.ndarray, cfg: IKConfig, warm: np.ndarray | None = None) -> np.ndarray:
    """Best of `warm` (if given), the rest posture and `restarts` random configurations for one target
    set; `warm` wins unless another seed beats its worst site by more than a millimetre (continuity).
    The seeds get a short solve each (a fifth of the iterations); the winner is then solved in full."""
    kin = ik.kin
    rng = np.random.default_rng(cfg.seed)
    seeds = [kin.rest[None], kin.sample(rng, cfg.restarts, margin=0.05)]
    if warm is not None:
        seeds.insert(0, np.asarray(warm, dtype=np.float64)[None])
    seeds = np.concatenate(seeds)  # (S, n)
    short = cfg.model_copy(
        update={"iterations": max(1, cfg.iterations // 5), "polish_iterations": max(1, cfg.polish_iterations // 5)}
    )
    full, ik.config = ik.config, short
    try:
        if isinstance(ik, TorchIK):
            q, res = ik.solve(np.broadcast_to(target, (len(seeds), N_SITES, 3)), seeds)
        else:
            q, res = np.empty_like(seeds), np.empty((len(seeds), N_SITES))
            for k, s in enumerate(seeds):
                q[k], res[k] = ik.solve(target, s), ik.last_residual
    finally:
        ik.config = full
    score = np.nanmax(np.where(np.isfinite(res), res, -np.inf), axis=1)
    best = int(np.argmin(score))
    if warm is not None and score[0] <= score[best] + 1e-3:
        best = 0
    if isinstance(ik, TorchIK):
        return ik.solve(target[None], q[best][None])[0][0]
    return ik.solve(target, q[best])


class _Track:
    """When to retry a warm-started frame with restarts. A human hand that the robot hand cannot match
    misses every frame by about the same amount (the embodiment gap): restarting there costs ten solves a
    frame and finds the same branch. A lost track shows as a jump over the reference (the last frame
    that missed by less than `lost_m`), or as a miss beyond `lost_m`."""

    def __init__(self, cfg: IKConfig, n: int = 1):
        self.cfg, self.ref = cfg, np.zeros(n)

    def lost(self, worst: np.ndarray, rows=slice(None)) -> np.ndarray:
        c = self.cfg
        worst = np.asarray(worst, np.float64)
        return c.recover & (worst > c.reach_tolerance_m) & ((worst > c.lost_m) | (worst > self.ref[rows] + c.reach_tolerance_m))

    def update(self, worst: np.ndarray, rows=slice(None)) -> None:
        worst = np.asarray(worst, np.float64)
        self.ref[rows] = np.where(worst <= self.cfg.lost_m, worst, self.ref[rows])


def _arm_reach(kin: RobotKinematics, kp: np.ndarray, q: np.ndarray, frames: np.ndarray, cfg: IKConfig) -> np.ndarray:
    """(T,) bool: False where the wrist alone, solved from the frame's solution (then from restarts), still
    misses `reach_tolerance_m`: that frame lies outside the arm's workspace. True elsewhere (also where
    the frame was not checked or has no wrist keypoint). Frame by frame on the MuJoCo solver (the same
    iteration as the torch one; from a nearby start it needs a few iterations, and it is the fast one at
    batch 1, which restarts are)."""
    arm = np.ones(len(kp), bool)
    idx = np.flatnonzero(frames & np.isfinite(kp[:, 0]).all(axis=1))
    if not len(idx):
        return arm
    # a yes/no at reach_tolerance needs no 10-micron solution and no rest pull (which would walk the whole
    # free posture, hand included, to rest)
    quick = cfg.model_copy(update={"rest_weight": 0.0, "tolerance_m": cfg.reach_tolerance_m / 10,
                                   "iterations": 30, "polish_iterations": 30})
    ik = MujocoIK(kin, quick)
    wrist = np.full((len(idx), N_SITES, 3), np.nan)
    wrist[:, 0] = kp[idx, 0]  # the fingertips dropped: NaN targets leave the problem
    r = np.empty(len(idx))
    for k, t in enumerate(idx):
        ik.solve(wrist[k], q[t])
        r[k] = ik.last_residual[0]
    for k in np.flatnonzero(r > cfg.reach_tolerance_m):
        r[k] = _residual(ik, wrist[k], _cold_start(ik, wrist[k], quick, warm=q[idx[k]]))[0]
    arm[idx] = r <= cfg.reach_tolerance_m
    return arm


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
        none = np.zeros(0, bool)
        return RetargetResult(q.astype(np.float32), res.astype(np.float32), none, kin.joint_names,
                              feasibility_report(res, cfg.reach_tolerance_m, none if cfg.diagnose else None),
                              none if cfg.diagnose else None)
    has = np.isfinite(kp).all(axis=2).any(axis=1)  # (T,) any valid site

    if solver == "mujoco":
        prev = None if q_init is None else kin.clip(np.asarray(q_init, dtype=np.float64))
        track = _Track(cfg)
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
                if track.lost(np.nanmax(res[t]))[0]:
                    q[t] = _cold_start(ik, kp[t], cfg, warm=prev)
                    res[t] = _residual(ik, kp[t], q[t])
            track.update(np.nanmax(res[t]))
            prev = q[t]
            if progress is not None and (t % 50 == 0 or t == T - 1):
                progress((t + 1) / T, f"ik frame {t + 1}/{T}")
        if has.any() and q_init is None:  # frames before the first target hold its solution
            q[: int(np.argmax(has))] = q[int(np.argmax(has))]
    else:
        # restarts are one target set at a time, where the MuJoCo solver is the fast one (the same iteration)
        one = MujocoIK(kin, cfg)
        n_chunks = max(1, min(T, chunks if chunks is not None else -(-T // 16)))
        bounds = np.linspace(0, T, n_chunks + 1).round().astype(int)
        starts, length = bounds[:-1], int(np.max(np.diff(bounds)))
        prev = np.zeros((n_chunks, n))
        track = _Track(cfg, n_chunks)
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
                    prev[c], seeded[c] = _cold_start(one, kp[t], cfg, warm=last_start), True
                    last_start = prev[c].copy()
            rows = np.flatnonzero(live & seeded & has[np.minimum(t_idx, T - 1)])
            if len(rows):
                qs, rs = ik.solve(kp[t_idx[rows]], prev[rows])
                for r in np.flatnonzero(track.lost(np.nanmax(rs, axis=1), rows)):
                    qs[r] = _cold_start(one, kp[t_idx[rows[r]]], cfg, warm=prev[rows[r]])
                    rs[r] = _residual(one, kp[t_idx[rows[r]]], qs[r])
                track.update(np.nanmax(rs, axis=1), rows)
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
    worst = np.nanmax(np.where(np.isfinite(res), res, -np.inf), axis=1)
    reachable = has & (worst <= cfg.reach_tolerance_m)
    if not np.isfinite(q).all():
        raise StageError("retarget: the IK produced non-finite joint values")
    arm = _arm_reach(kin, kp, q, has & ~reachable, cfg) if cfg.diagnose else None
    report = feasibility_report(res, cfg.reach_tolerance_m, arm)
    return RetargetResult(q.astype(np.float32), res.astype(np.float32), reachable, list(kin.joint_names), report, arm)


# --- the robot's view of a human hand --------------------------------------------------------------------


def robot_view(
    keypoints: np.ndarray,
    robot: RobotKinematics | str | Path,
    T_base_from_world: np.ndarray,
    episode_ends: np.ndarray | None = None,
    solver: Literal["mujoco", "torch"] = "torch",
    config: IKConfig | None = None,
) -> np.ndarray:
    """The robot's own six keypoints where it follows a human keypoint trajectory: forward kinematics of
    the IK solution, (N, 6, 3) in the keypoints' frame. `keypoints` (N, 6, 3) world frame (NaN where
    unknown: NaN out), `T_base_from_world` maps them into the robot model's frame, `episode_ends` cuts
    them into trajectories solved separately (each warm-started frame to frame, as `retarget` does).

    On the robot a policy's hand token is the forward kinematics of its joint state; a human hand it
    cannot take the shape of shows up there as another hand (10-35 mm off per site on the synthesized
    demonstrations). Training on this view gives the policy the token it will observe."""
    kin = _resolve(robot)
    kp = np.asarray(keypoints, np.float64)
    if kp.ndim != 3 or kp.shape[1:] != (N_SITES, 3):
        raise ConfigError(f"robot_view: keypoints must be (N, {N_SITES}, 3), got {kp.shape}")
    T_bw = np.asarray(T_base_from_world, np.float64)
    T_wb = np.linalg.inv(T_bw)
    ends = np.asarray([len(kp)] if episode_ends is None else episode_ends, np.int64)
    cfg = (config or IKConfig()).model_copy(update={"diagnose": False})
    out = np.full_like(kp, np.nan)
    start = 0
    for end in ends:
        seg = kp[start:end]
        has = np.isfinite(seg).all(axis=(1, 2))
        if has.any():
            r = retarget(transform_points(T_bw, seg), kin, solver=solver, config=cfg)
            fk = transform_points(T_wb, kin.fk(r.q.astype(np.float64)))
            out[start:end][has] = fk[has]
        start = int(end)
    return out
