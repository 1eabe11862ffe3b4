"""IK benchmarks: solve rates of both solvers, against dex-retargeting, and residuals on reachable targets.

Figures (one JSON line each on stdout):
- ik_solves_per_s_b1: MuJoCo-native DLS (`MujocoIK`), one target set at a time, warm-started along
  trajectories (the online loop's case);
- ik_solves_per_s_b1024: the pytorch-kinematics solver (`TorchIK`) on 1024 trajectories side by side,
  torch.set_num_threads(2), each row warm-started from its previous frame (the same at one thread is in
  its settings: on a loaded shared machine two intra-op threads can be far slower than one);
- ik_speedup_vs_dex_retargeting: ik_solves_per_s_b1 / dex-retargeting's PositionOptimizer (nlopt SLSQP on
  pinocchio) on the same robot (exported to URDF here, couplings through its MimicJointKinematicAdaptor)
  and the same trajectories in the same run; omitted, with a note, if dex_retargeting is not installed;
- ik_residual_median_mm, ik_residual_p95_mm: the worst site's residual per frame (MuJoCo solver) on
  reachable targets: FK of random smooth joint trajectories inside the limits (goal <= 1 mm median).
- ik_feasible_fraction: the share of a synthesized human demonstration's frames (`dppipe.sim.synth`,
  pick-and-place of the five objects over the four start cells, ground-truth keypoints, physics only)
  that the robot reaches with every site within the ik_retarget stage's reach tolerance (1 cm), with
  that stage's defaults (on the MuJoCo solver, which agrees with its torch one and is faster at the
  small batches of one trajectory). Its settings split the misses by cause: `arm_reachable_fraction`
  (the wrist alone reachable: the rest is outside the arm's workspace) and `free_hand_feasible_fraction`
  (a robot hand floating free, no arm, fitted to the same six keypoints by least squares: the bound the
  hand's shape alone sets); and the fractions at 2 and 3 cm.
- ik_arm_reachable_fraction: the first of those as its own figure.
- ik_online_ms_per_step: the deploy loop's IK (`DeployConfig.ik_config()`) per control step on synthesized
  human keypoints, each frame warm-started from the last; ik_online_ms_per_step_stall10 the same with
  IKConfig's stall setting (10 iterations without progress end a phase), alternated with it in the same
  run; ik_online_speedup their ratio, with how far the two solutions' worst-site residuals are apart.
- deploy_wall_s_per_sim_s: the control loop without a policy (open-loop replays of synthesized
  demonstrations: IK, force injection, physics), wall seconds per simulated second, with the stall10
  reference and their ratio in its settings.

    python bench/ik.py [--quick] [--only feasibility|online]
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, figure, note, parser  # noqa: E402

REAL_ROBOT = ROOT / "manifests" / "robots" / "openarm_inspire.yaml"
TEST_ROBOT = ROOT / "tests" / "assets" / "ik_test_robot.yaml"


def trajectories(kin, rng, n: int, T: int, n_way: int = 4):
    """(n, T, n_act) smooth joint paths through random waypoints inside the limits, and their FK (n, T, 6, 3)."""
    U = np.empty((n, T, kin.n_act))
    s = np.linspace(0, n_way - 1, T)
    for k in range(n):
        way = kin.sample(rng, n_way, margin=0.15)
        U[k] = np.stack([np.interp(s, np.arange(n_way), way[:, j]) for j in range(kin.n_act)], axis=1)
    return U, kin.fk(U.reshape(-1, kin.n_act)).reshape(n, T, 6, 3)


# --- dex-retargeting on the same robot -------------------------------------------------------------


def mjcf_to_urdf(kin) -> str:
    """The bodies between the world and the keypoint sites as a URDF (sites become fixed links)."""
    import mujoco

    from dppipe.robot.kinematics import _mat_from_pos_quat, _translation

    m = kin.model
    if np.any(kin.qpos0[kin.qpos_adr] != 0):
        raise RuntimeError("mjcf_to_urdf: joints with a nonzero qpos0 (ref) are not handled")
    from scipy.spatial.transform import Rotation

    def origin(T):
        rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
        return f'<origin xyz="{T[0, 3]:.9g} {T[1, 3]:.9g} {T[2, 3]:.9g}" rpy="{rpy[0]:.9g} {rpy[1]:.9g} {rpy[2]:.9g}"/>'

    inertial = '<inertial><mass value="0.01"/><inertia ixx="1e-6" iyy="1e-6" izz="1e-6" ixy="0" ixz="0" iyz="0"/></inertial>'
    links, joints = ['<link name="world">' + inertial + "</link>"], []
    needed = set()
    for s in kin.site_ids:
        b = int(m.site_bodyid[s])
        while b > 0:
            needed.add(b)
            b = int(m.body_parentid[b])
    chain = set(kin.chain_joint_names)
    link_of = {0: "world"}
    name = lambda b: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)  # noqa: E731
    for b in sorted(needed):
        parent, pending = link_of[int(m.body_parentid[b])], _mat_from_pos_quat(m.body_pos[b], m.body_quat[b])
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            jn = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
            if jn not in chain:
                continue
            p = m.jnt_pos[j]
            child = f"{name(b)}__{jn}"
            lo, hi = m.jnt_range[j] if m.jnt_limited[j] else (-3.14, 3.14)
            links.append(f'<link name="{child}">{inertial}</link>')
            joints.append(
                f'<joint name="{jn}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
                f'{origin(pending @ _translation(p))}<axis xyz="{" ".join(f"{a:.9g}" for a in m.jnt_axis[j])}"/>'
                f'<limit lower="{lo}" upper="{hi}" effort="10" velocity="10"/></joint>'
            )
            parent, pending = child, _translation(-p)
        links.append(f'<link name="{name(b)}">{inertial}</link>')
        joints.append(f'<joint name="{name(b)}__fixed" type="fixed"><parent link="{parent}"/><child link="{name(b)}"/>{origin(pending)}</joint>')
        link_of[b] = name(b)
    for s in kin.site_ids:
        sn = "site_" + mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, int(s))
        links.append(f'<link name="{sn}">{inertial}</link>')
        joints.append(
            f'<joint name="{sn}__fixed" type="fixed"><parent link="{link_of[int(m.site_bodyid[s])]}"/>'
            f'<child link="{sn}"/>{origin(_mat_from_pos_quat(m.site_pos[s], m.site_quat[s]))}</joint>'
        )
    return '<robot name="bench">' + "".join(links) + "".join(joints) + "</robot>"


def dex_optimizer(kin):
    from dex_retargeting.kinematics_adaptor import MimicJointKinematicAdaptor
    from dex_retargeting.optimizer import PositionOptimizer
    from dex_retargeting.robot_wrapper import RobotWrapper

    import mujoco

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "robot.urdf"
        path.write_text(mjcf_to_urdf(kin))
        robot = RobotWrapper(str(path))
    sites = ["site_" + mujoco.mj_id2name(kin.model, mujoco.mjtObj.mjOBJ_SITE, int(s)) for s in kin.site_ids]
    opt = PositionOptimizer(robot, kin.joint_names, sites, np.arange(6))
    cp = kin.robot.couplings
    if cp:
        opt.set_kinematic_adaptor(
            MimicJointKinematicAdaptor(
                robot, kin.joint_names, [c.source for c in cp], [c.joint for c in cp], [c.ratio for c in cp], [c.offset for c in cp]
            )
        )
    opt.set_joint_limit(np.stack([kin.lower, kin.upper], axis=1))
    return opt


# --- feasibility of human demonstrations -------------------------------------------------------------


def human_keypoints(n: int, seed: int = 0) -> list[tuple[str, np.ndarray]]:
    """(name, (T, 6, 3) camera-frame keypoints) of n synthesized pick-and-place demonstrations (no rendering)."""
    from dppipe.sim.synth import plan_episode, run_plan

    out = []
    for i in range(n):
        plan = plan_episode(i, "pick-place", ["bottle", "box", "ball", "towel", "teddy"], seed, False)
        demo, rec, _ = run_plan(plan, (64, 36), render=False, seed=seed)
        demo.close()
        out.append((plan.name, np.asarray(rec["joints"], np.float64)[:, [0, 4, 8, 12, 16, 20]]))
    return out


def free_hand_residuals(kin, targets: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(T, 6) residuals of the robot hand floating free (wrist pose + hand joints, no arm) fitted to targets
    (T, 6, 3) robot frame by bounded least squares, each frame started from the arm's solution q (T, n_act)
    (so the bound is never worse than what the arm achieved)."""
    import mujoco
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    from dppipe.robot.kinematics import transform_points

    hand = [kin.joint_names.index(j) for j in kin.robot.hand_joints]
    body = int(kin.model.site_bodyid[kin.site_ids[0]])  # the wrist site's body carries the hand
    data = mujoco.MjData(kin.model)

    def body_pose(u):
        data.qpos[:] = kin.qpos(u)
        mujoco.mj_kinematics(kin.model, data)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = data.xmat[body].reshape(3, 3), data.xpos[body]
        return T

    T0inv = np.linalg.inv(body_pose(kin.rest))

    def local(uh):  # the six sites in the hand body's frame for hand joints uh
        u = kin.rest.copy()
        u[hand] = uh
        return transform_points(T0inv, kin.fk(u))

    lo = np.r_[np.full(6, -np.inf), kin.lower[hand]]
    hi = np.r_[np.full(6, np.inf), kin.upper[hand]]
    out = np.full((len(targets), 6), np.nan)
    for t, (x, u) in enumerate(zip(targets, q)):
        ok = np.isfinite(x).all(axis=1)
        if not ok.any():
            continue
        Tb = body_pose(u)
        z0 = np.r_[Rotation.from_matrix(Tb[:3, :3]).as_rotvec(), Tb[:3, 3], np.clip(u[hand], kin.lower[hand], kin.upper[hand])]

        def f(z, x=x, ok=ok):
            R = Rotation.from_rotvec(z[:3]).as_matrix()
            return ((local(z[6:]) @ R.T + z[3:6]) - x)[ok].ravel()

        z = least_squares(f, z0, bounds=(lo, hi), xtol=1e-10, ftol=1e-10).x
        out[t, ok] = np.linalg.norm(f(z).reshape(-1, 3), axis=1)
    return out


def feasibility_figures(quick: bool) -> None:
    from dppipe.robot.ik import retarget
    from dppipe.robot.kinematics import RobotKinematics, transform_points
    from dppipe.sim.world import Camera
    from stages.ik_retarget import Params

    if not REAL_ROBOT.exists():
        note("the openarm_inspire robot is not in this checkout: ik_feasible_fraction omitted")
        return
    p = Params()
    kin = RobotKinematics.load(REAL_ROBOT)
    T_base_from_cam = kin.T_base_from_camera(Camera().T_mj_from_cam())
    n, stride = (5, 6) if quick else (20, 3)
    t0 = time.perf_counter()
    demos = human_keypoints(n)
    note(f"synthesized {n} human demonstrations (physics only) in {time.perf_counter() - t0:.0f}s")
    tol = p.reach_tolerance_m
    res, arm, free, per_demo = [], [], [], {}
    for name, kp_cam in demos:
        kp = transform_points(T_base_from_cam, kp_cam)
        r = retarget(kp, kin, solver="mujoco", config=p.ik_config())  # the stage's torch solver agrees (tested)
        res.append(r.residuals)
        arm.append(r.arm_reachable)
        fr = free_hand_residuals(kin, kp[::stride], r.q[::stride].astype(np.float64))
        free.append(fr)
        per_demo[name] = {"feasible": round(r.feasibility["reachable_fraction"], 3),
                          "arm_reachable": round(r.feasibility["arm_reachable_fraction"], 3),
                          "free_hand": round(float(np.mean(np.nanmax(fr, axis=1) <= tol)), 3)}
        note(f"{name}: {per_demo[name]}")
    R, A, F = np.concatenate(res), np.concatenate(arm), np.concatenate(free)
    worst = np.nanmax(R, axis=1)
    feasible = float(np.mean(worst <= tol))
    settings = {
        "demos": n, "frames": len(R), "source": "dppipe.sim.synth pick-and-place, ground-truth keypoints, seed 0",
        "solver": "mujoco (ik_retarget's defaults otherwise)", "reach_tolerance_mm": tol * 1e3,
        "feasible_fraction_at_20mm": round(float(np.mean(worst <= 0.02)), 4),
        "feasible_fraction_at_30mm": round(float(np.mean(worst <= 0.03)), 4),
        "arm_reachable_fraction": round(float(A.mean()), 4),
        "free_hand_feasible_fraction": round(float(np.mean(np.nanmax(F, axis=1) <= tol)), 4),
        "free_hand_feasible_fraction_at_20mm": round(float(np.mean(np.nanmax(F, axis=1) <= 0.02)), 4),
        "free_hand_frame_stride": stride,
        "site_median_mm": dict(zip(["wrist", "thumb", "index", "middle", "ring", "pinky"],
                                   [round(float(v) * 1e3, 1) for v in np.nanmedian(R, axis=0)])),
        "free_hand_site_median_mm": dict(zip(["wrist", "thumb", "index", "middle", "ring", "pinky"],
                                             [round(float(v) * 1e3, 1) for v in np.nanmedian(F, axis=0)])),
        "per_demo": per_demo, "load_average_1min_at_start": round(os.getloadavg()[0], 2),
    }
    figure("ik_feasible_fraction", round(feasible, 4), "fraction",
           "the share of human frames the robot reaches within 1 cm (the paper names infeasible targets as its first limitation)",
           **settings)
    figure("ik_arm_reachable_fraction", round(float(A.mean()), 4), "fraction",
           "the share of human frames whose wrist the arm reaches within 1 cm", demos=n, frames=len(R),
           reach_tolerance_mm=tol * 1e3)


def online_figures(quick: bool) -> None:
    """The deploy loop's IK on human keypoints: each frame warm-started from the last, as at 20 Hz control.
    The deployed stall setting against IKConfig's (10), alternated per demonstration in the same run."""
    from dppipe.robot.ik import MujocoIK
    from dppipe.robot.kinematics import RobotKinematics, transform_points
    from dppipe.sim.deploy import DeployConfig
    from dppipe.sim.world import Camera

    if not REAL_ROBOT.exists():
        note("the openarm_inspire robot is not in this checkout: ik_online figures omitted")
        return
    kin = RobotKinematics.load(REAL_ROBOT)
    T_base_from_cam = kin.T_base_from_camera(Camera().T_mj_from_cam())
    deployed = DeployConfig().ik_config()
    configs = {"deployed": deployed, "stall10": deployed.model_copy(update={"stall_iterations": 10})}
    n, stride = (3, 2) if quick else (10, 1)
    demos = human_keypoints(n, seed=1)
    t = {k: 0.0 for k in configs}
    its = {k: [] for k in configs}
    res = {k: [] for k in configs}
    steps = 0
    for i, (name, kp_cam) in enumerate(demos):
        kp = transform_points(T_base_from_cam, kp_cam[::stride])
        order = list(configs) if i % 2 == 0 else list(configs)[::-1]
        for key in order:  # alternated: a load change on this shared machine hits both alike
            ik = MujocoIK(kin, configs[key])
            q = None
            t0 = time.perf_counter()
            for x in kp:
                q = ik.solve(x, q)
                its[key].append(ik.last_iterations)
                res[key].append(np.nanmax(ik.last_residual))
            t[key] += time.perf_counter() - t0
        steps += len(kp)
    ms = {k: t[k] / steps * 1e3 for k in configs}
    gap = np.abs(np.array(res["deployed"]) - np.array(res["stall10"])) * 1e3
    common = {"demos": n, "steps": steps, "frame_stride": stride, "robot": kin.robot.name,
              "source": "dppipe.sim.synth pick-and-place, ground-truth keypoints, seed 1 (physics only)",
              "iterations": deployed.iterations, "polish_iterations": deployed.polish_iterations,
              "load_average_1min_at_start": round(os.getloadavg()[0], 2)}
    figure("ik_online_ms_per_step", round(ms["deployed"], 3), "ms", "(the deploy loop's IK per control step)",
           stall_iterations=deployed.stall_iterations, mean_iterations=round(float(np.mean(its["deployed"])), 1),
           worst_site_residual_median_mm=round(float(np.median(res["deployed"]) * 1e3), 2), **common)
    figure("ik_online_ms_per_step_stall10", round(ms["stall10"], 3), "ms", "(IKConfig's stall setting, the reference)",
           stall_iterations=10, mean_iterations=round(float(np.mean(its["stall10"])), 1),
           worst_site_residual_median_mm=round(float(np.median(res["stall10"]) * 1e3), 2), **common)
    figure("ik_online_speedup", round(ms["stall10"] / ms["deployed"], 3), "ratio", "> 1 at the same residual",
           residual_gap_median_mm=round(float(np.median(gap)), 3), residual_gap_p99_mm=round(float(np.percentile(gap, 99)), 3),
           **common)

    # the whole loop without a policy: open-loop replays of synthesized demonstrations (IK, force injection,
    # physics), wall seconds per simulated second, both settings alternated
    from dppipe.sim.deploy import replay_demo
    from dppipe.sim.synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        eps = synthesize(tmp, objects=["bottle", "ball"], episodes=2 if quick else 4, seed=1, resolution=(64, 36),
                         videos=False)
        wall = {k: 0.0 for k in configs}
        sim = {k: 0.0 for k in configs}
        ok = {k: 0 for k in configs}
        for i, ep in enumerate(eps):
            for key in (list(configs) if i % 2 == 0 else list(configs)[::-1]):
                cfg = DeployConfig(resolution=(64, 36), ik_stall_iterations=configs[key].stall_iterations)
                t0 = time.perf_counter()
                r = replay_demo(ep, cfg, speed=0.5)
                wall[key] += time.perf_counter() - t0
                sim[key] += r.time_s
                ok[key] += int(r.success)
    rate = {k: wall[k] / sim[k] for k in configs}
    figure("deploy_wall_s_per_sim_s", round(rate["deployed"], 4), "ratio",
           "(the control loop's cost: < 1 runs faster than real time)", replays=len(eps), successes=ok["deployed"],
           stall_iterations=deployed.stall_iterations, stall10=round(rate["stall10"], 4),
           successes_stall10=ok["stall10"], speedup=round(rate["stall10"] / rate["deployed"], 3),
           what="open-loop replays at half speed (IK, force injection, 2 ms physics at 20 Hz control; no policy, no rendering)",
           load_average_1min_at_start=common["load_average_1min_at_start"])


# --- the figures -------------------------------------------------------------------------------------


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--only", choices=["feasibility", "online"], help="run one part only")
    args = ap.parse_args()
    if args.only == "feasibility":
        feasibility_figures(args.quick)
        return
    if args.only == "online":
        online_figures(args.quick)
        return
    import torch

    from dppipe.robot.ik import MujocoIK, TorchIK
    from dppipe.robot.kinematics import RobotKinematics

    torch.set_num_threads(2)
    manifest = REAL_ROBOT if REAL_ROBOT.exists() else TEST_ROBOT
    kin = RobotKinematics.load(manifest)
    rng = np.random.default_rng(0)
    n_traj, T = (3, 40) if args.quick else (10, 100)
    U, X = trajectories(kin, rng, n_traj, T)
    common = {"robot": kin.robot.name, "n_act": kin.n_act, "trajectories": n_traj, "frames": T,
              "targets": "FK of smooth random joint paths (4 waypoints, 15% limit margin)",
              "warm_start": "previous frame's solution; frame 0 from the true configuration",
              "load_average_1min_at_start": round(os.getloadavg()[0], 2)}

    # batch 1, MuJoCo-native
    ik = MujocoIK(kin)
    res, its = [], []
    t0 = time.perf_counter()
    for k in range(n_traj):
        q = U[k, 0]
        for t in range(T):
            q = ik.solve(X[k, t], q)
            res.append(np.max(ik.last_residual))
            its.append(ik.last_iterations)
    dt_b1 = time.perf_counter() - t0
    rate_b1 = n_traj * T / dt_b1
    res_mm = np.array(res) * 1e3
    note(f"mujoco b1: {rate_b1:.0f} solves/s, mean {np.mean(its):.1f} iterations, residual median {np.median(res_mm):.4f} mm")
    figure("ik_solves_per_s_b1", round(rate_b1, 1), "solves/s", "about 20x the batch-1 rate of the torch solver",
           solver="mujoco", mean_iterations=round(float(np.mean(its)), 2), **common)

    # batch 1024, pytorch-kinematics
    B, Tb = 1024, (3 if args.quick else 12)
    Ub, Xb = trajectories(kin, rng, B, Tb)
    tik = TorchIK(kin)
    tik.solve(Xb[:2, 0], Ub[:2, 0])  # warm-up

    def batched_rate(threads: int) -> tuple[float, np.ndarray]:
        torch.set_num_threads(threads)
        q, res = Ub[:, 0], []
        t0 = time.perf_counter()
        for t in range(Tb):
            q, r = tik.solve(Xb[:, t], q)
            res.append(r.max(axis=1))
        return B * Tb / (time.perf_counter() - t0), np.concatenate(res)

    rate_b1t, _ = batched_rate(1)  # for comparison: on a shared machine intra-op threads can cost more than they give
    rate_b, res_b = batched_rate(2)
    # and the torch solver at batch 1, for the ratio the issue names
    t0 = time.perf_counter()
    q1 = U[0, 0][None]
    for t in range(min(T, 20)):
        q1, _ = tik.solve(X[0, t][None], q1)
    rate_t1 = min(T, 20) / (time.perf_counter() - t0)
    note(f"torch b1024: {rate_b:.0f} solves/s with 2 threads, {rate_b1t:.0f} with 1; torch b1: {rate_t1:.1f} solves/s (mujoco b1 / torch b1 = {rate_b1 / rate_t1:.1f}x)")
    figure("ik_solves_per_s_b1024", round(rate_b, 1), "solves/s", "batched offline retargeting", solver="torch",
           batch=B, threads=2, steps=Tb, one_thread_solves_per_s=round(rate_b1t, 1),
           torch_b1_solves_per_s=round(rate_t1, 2),
           mujoco_b1_over_torch_b1=round(rate_b1 / rate_t1, 2),
           residual_median_mm=round(float(np.median(res_b) * 1e3), 5),
           **{k: v for k, v in common.items() if k not in ("trajectories", "frames")})

    # dex-retargeting's position optimiser on the same robot and trajectories
    try:
        import dex_retargeting  # noqa: F401
    except ImportError:
        note("dex_retargeting is not installed: ik_speedup_vs_dex_retargeting omitted")
    else:
        opt = dex_optimizer(kin)
        n_dex = min(n_traj, 3)
        res_d = []
        t0 = time.perf_counter()
        for k in range(n_dex):
            q = U[k, 0].astype(np.float64)
            for t in range(T):
                # dex returns float32, which can land 1e-9 past its own (limit - 1e-3) bound and make
                # nlopt refuse the next start; its SeqRetargeting clips to the limits the same way
                q = np.clip(opt.retarget(X[k, t], np.array([]), q).astype(np.float64), kin.lower, kin.upper)
                res_d.append(np.linalg.norm(kin.fk(q) - X[k, t], axis=1).max())
        dt_d = time.perf_counter() - t0
        rate_d = n_dex * T / dt_d
        note(f"dex-retargeting PositionOptimizer: {rate_d:.0f} solves/s, residual median {np.median(res_d) * 1e3:.3f} mm")
        figure("ik_speedup_vs_dex_retargeting", round(rate_b1 / rate_d, 2), "x", "> 1 (dex-retargeting: 114 solves/s on the issue's machine)",
               ours_solves_per_s=round(rate_b1, 1), dex_solves_per_s=round(rate_d, 1),
               dex_residual_median_mm=round(float(np.median(res_d) * 1e3), 4),
               dex_residual_p95_mm=round(float(np.percentile(res_d, 95) * 1e3), 4),
               dex_version=__import__("importlib.metadata").metadata.version("dex_retargeting"),
               dex_frames=n_dex * T, **common)

    figure("ik_residual_median_mm", round(float(np.median(res_mm)), 5), "mm", "<= 1 mm", solver="mujoco", **common)
    figure("ik_residual_p95_mm", round(float(np.percentile(res_mm, 95)), 5), "mm", "small", solver="mujoco",
           max_mm=round(float(res_mm.max()), 4), **common)
    feasibility_figures(args.quick)
    online_figures(args.quick)


if __name__ == "__main__":
    main()
