"""The hand while it holds an object: where the tracker loses it, and how it is carried.

While a hand holds an object it is at its hardest to track: the object hides the fingers, the second
view often loses the hand, and the detector takes the back of the curled hand for the other hand's palm.
What is left in those frames is usually the hand seen in one view. Two facts carry the hand through:

- The palm is rigid. Its five joints (wrist and the four finger MCPs) have one layout per sequence (the
  fixed-shape model), so where one view sees them, a perspective-n-point solve against that layout puts
  the palm in 3D (`palm_template`, `palm_pnp`). Its direction from the camera is as good as the pixels
  (a few millimetres); its depth comes only from the palm's apparent size and is centimetres off, and
  mostly by the same amount over a run of frames.
- A grasp is rigid. While the fingers hold the object the hand does not change its shape, it only moves
  (`carry_hold`): the hand as last seen at the grasp's onset, moved along the palm's track, until the
  release. The track takes its position from the frames the fit trusts and its motion from the one-view
  palm solves in between (their depth error cancels in the motion), smoothed (`fuse_track`).
"""

from __future__ import annotations

import numpy as np

from dppipe.vision.handmodel import kabsch, runs

PALM_JOINTS = (0, 5, 9, 13, 17)  # wrist and the four finger MCPs: the rigid part of the hand


def palm_template(joints: np.ndarray, valid: np.ndarray) -> np.ndarray | None:
    """(T, 21, 3) fitted joints and (T,) validity -> (5, 3) the palm's joints about their centre, the
    median over valid frames after rigid alignment to the first; None without a valid frame."""
    J = np.asarray(joints, dtype=np.float64)
    ok = np.flatnonzero(np.asarray(valid, bool) & np.isfinite(J[:, list(PALM_JOINTS)]).all((1, 2)))
    if len(ok) == 0:
        return None
    ref = J[ok[0]][list(PALM_JOINTS)]
    ref = ref - ref.mean(0)
    aligned = []
    for t in ok:
        P = J[t][list(PALM_JOINTS)]
        P = P - P.mean(0)
        aligned.append(P @ kabsch(P, ref)[0].T)
    return np.median(np.stack(aligned), axis=0)


def palm_direction(uv: np.ndarray, centres: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(T, 3) unit vectors in the camera frame from the wrist to the palm's centre, from one view's pixels
    (T, 21, 2) and the palm centres (T, 3) (`palm_pnp`): the wrist is put on its ray at the centre's depth,
    so the vector lies across the line of sight; its direction in the image is what one view tells (the
    hand's turn about the line of sight), whichever hand the detector took it for (the wrist and the
    palm's centre keep their places when the thumb and pinky change sides). NaN where unknown."""
    uv = np.asarray(uv, dtype=np.float64)
    c = np.asarray(centres, dtype=np.float64)
    Kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    ray = np.concatenate([uv[:, 0], np.ones((len(uv), 1))], axis=1) @ Kinv.T  # (T, 3), z = 1
    wrist = ray * c[:, 2:3]
    d = c - wrist
    with np.errstate(invalid="ignore", divide="ignore"):
        return d / np.linalg.norm(d, axis=1, keepdims=True)


def palm_pnp(uv: np.ndarray, template: np.ndarray, K: np.ndarray, max_px: float = 3.0) -> np.ndarray:
    """The palm's centre (T, 3) in the camera frame from its five joints' pixels in one view (T, 21, 2)
    (NaN where none) and the sequence's palm layout (`palm_template`).

    The palm's joints are nearly coplanar, so the layout and its mirror image fit a view about equally
    well; both are tried (a detection taken for the other hand has the palm's pixels mirrored) and the
    one with the lower reprojection error is kept. A frame whose best mean reprojection error exceeds
    `max_px` (the pixels are no palm of this layout) is NaN."""
    import cv2

    uv = np.asarray(uv, dtype=np.float64)
    T = uv.shape[0]
    out = np.full((T, 3), np.nan)
    tm = np.asarray(template, dtype=np.float64)
    layouts = (tm, tm * np.array([-1.0, 1.0, 1.0]))
    Kd = np.asarray(K, dtype=np.float64)
    for t in range(T):
        px = uv[t][list(PALM_JOINTS)]
        if not np.isfinite(px).all():
            continue
        best = None
        for L in layouts:
            ok, rv, tv = cv2.solvePnP(L, px, Kd, None, flags=cv2.SOLVEPNP_SQPNP)
            if not ok or tv[2, 0] <= 0.05:
                continue
            proj, _ = cv2.projectPoints(L, rv, tv, Kd, None)
            err = float(np.linalg.norm(proj[:, 0] - px, axis=1).mean())
            if best is None or err < best[0]:
                best = (err, tv.ravel())
        if best is not None and best[0] <= max_px:
            out[t] = best[1]
    return out


def fuse_track(anchors: np.ndarray, motion: np.ndarray, *, sigma_anchor_m: float = 0.005,
               sigma_motion_m: float = 0.01, sigma_abs_m: float | None = None, sigma_accel_m: float = 0.003,
               max_step: int = 3, iterations: int = 3) -> np.ndarray:
    """One 3D track (n, 3) from positions trusted absolutely (`anchors`, NaN where none: the fitted hand)
    and positions trusted only in their motion (`motion`, NaN where none: one-view palm solves, whose
    depth is off by about the same over a run). Least squares per axis with terms: anchors (sigma
    `sigma_anchor_m`), the motion between motion frames at most `max_step` apart (`sigma_motion_m`,
    robust: Huber-reweighted `iterations` times), optionally the motion frames' absolute position,
    weakly (`sigma_abs_m`; off by default: on synthesized demos, seed 100, the hold's wrist error was
    28 mm without it against 32 at 0.05 m), and the acceleration (`sigma_accel_m` per frame squared). Frames with neither are
    filled by the acceleration term (a straight line between known ends)."""
    A = np.asarray(anchors, dtype=np.float64)
    M = np.asarray(motion, dtype=np.float64)
    n = A.shape[0]
    out = np.full((n, 3), np.nan)
    a_ok = np.isfinite(A).all(1)
    m_ok = np.isfinite(M).all(1)
    if not (a_ok.any() or m_ok.any()):
        return out
    mf = np.flatnonzero(m_ok)
    pairs = [(i, j) for i, j in zip(mf[:-1], mf[1:]) if j - i <= max_step]
    D2 = np.zeros((max(n - 2, 0), n))
    for r in range(n - 2):
        D2[r, r:r + 3] = (1.0, -2.0, 1.0)
    H0 = D2.T @ D2 / sigma_accel_m**2
    if not a_ok.any() and not sigma_abs_m:  # nothing fixes the position but the motion frames themselves
        sigma_abs_m = 0.05
    w_pair = np.ones(len(pairs))
    for _ in range(max(1, iterations)):
        H = H0.copy()
        g = np.zeros((n, 3))
        for t in np.flatnonzero(a_ok):
            H[t, t] += 1.0 / sigma_anchor_m**2
            g[t] += A[t] / sigma_anchor_m**2
        for t in mf if sigma_abs_m else ():
            H[t, t] += 1.0 / sigma_abs_m**2
            g[t] += M[t] / sigma_abs_m**2
        for (i, j), w in zip(pairs, w_pair):
            c = w / sigma_motion_m**2
            d = M[j] - M[i]
            H[i, i] += c
            H[j, j] += c
            H[i, j] -= c
            H[j, i] -= c
            g[j] += c * d
            g[i] -= c * d
        H[np.diag_indices(n)] += 1e-9
        out = np.linalg.solve(H, g)
        if not pairs:
            break
        r = np.array([np.linalg.norm((out[j] - out[i]) - (M[j] - M[i])) for i, j in pairs]) / sigma_motion_m
        w_pair = np.where(r <= 1.5, 1.0, 1.5 / np.maximum(r, 1e-12))
    return out


def hold_runs(contacts: np.ndarray, min_fingers: int = 2, max_gap: int = 5, min_frames: int = 5) -> list[tuple[int, int]]:
    """Half-open runs of frames in which at least `min_fingers` fingers are in contact (a grasp), runs
    less than `max_gap` frames apart joined, runs shorter than `min_frames` dropped."""
    joined: list[list[int]] = []
    for s, e in runs(np.asarray(contacts).astype(bool).sum(1) >= min_fingers):
        if joined and s - joined[-1][1] < max_gap:
            joined[-1][1] = e
        else:
            joined.append([s, e])
    return [(s, e) for s, e in joined if e - s >= min_frames]


def _turn(d0: np.ndarray, d: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Signed angles (n,) about the unit `axis` (n, 3) from d0 (3,) to each d (n, 3), both projected
    across the axis; NaN where d is."""
    p0 = d0[None] - (axis @ d0)[:, None] * axis
    p = d - np.sum(d * axis, 1, keepdims=True) * axis
    return np.arctan2(np.sum(np.cross(p0, p) * axis, 1), np.sum(p0 * p, 1))


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: rows of v (m, 3) turned by `angle` about the unit `axis` (3,)."""
    c, s = np.cos(angle), np.sin(angle)
    return v * c + np.cross(axis, v) * s + np.outer(v @ axis, axis) * (1 - c)


def carry_hold(keypoints: np.ndarray, valid: np.ndarray, contacts: np.ndarray, palm: np.ndarray | None = None,
               palm_fitted: np.ndarray | None = None, palm_dir: np.ndarray | None = None,
               view_axis: np.ndarray | None = None, *, onset_window: int = 10, after_window: int = 3,
               turn_window: int = 5, **fuse) -> tuple[np.ndarray, np.ndarray]:
    """The hand through each grasp (`hold_runs` of `contacts`) as a rigid body moved along the palm's track.

    keypoints (T, 6, 3) NaN or anything where not `valid` (T,); palm (T, 3) the palm's centre where
    known (NaN elsewhere), `palm_fitted` (T,) where it comes from the fitted hand (the rest are one-view
    solves, trusted in their motion only); without a palm track the wrist keypoint of valid frames is the
    track. For a grasp [s, e): the reference is the last valid frame in [s - onset_window, s +
    after_window]; the hand's keypoints relative to the palm there are kept through the grasp; the
    palm's track from the reference to the first valid frame at or after e (the hand seen again after the
    release; the episode's end if never) is `fuse_track` of the fitted palms (anchors) and the one-view
    palms (motion). With `palm_dir` (T, 3, wrist to palm centre, `palm_direction`) and `view_axis` (T, 3,
    the camera's line of sight in the same frame) the hand also turns about the line of sight through the
    palm's centre as the palm does (a hand putting an object down turns it; a running median over
    `turn_window` frames either side, interpolated where unknown); the tilts one view cannot tell are
    left as at the onset. Every frame of the grasp after the reference gets that hand, valid ones included
    (their fingertips are the ones the object hides). A grasp without a reference is left as it is.

    Returns (keypoints (T, 6, 3), carried (T,) bool: the frames set here)."""
    kp = np.array(keypoints, dtype=np.float64, copy=True)
    valid = np.asarray(valid, bool) & np.isfinite(kp).all((1, 2))
    T = kp.shape[0]
    carried = np.zeros(T, bool)
    if palm is None:
        P = np.where(valid[:, None], kp[:, 0], np.nan)
        fitted = valid.copy()
    else:
        P = np.asarray(palm, dtype=np.float64)
        fitted = (np.asarray(palm_fitted, bool) if palm_fitted is not None else np.zeros(T, bool)) & valid
        P = np.where((fitted | ~valid)[:, None], P, np.nan)  # a valid frame's palm is the fit's
    known = np.isfinite(P).all(1)
    good = valid & fitted & known  # frames whose hand and palm the fit trusts
    for s, e in hold_runs(contacts):
        lo = max(0, s - onset_window)
        cand = np.flatnonzero(good[lo:min(T, s + after_window + 1)])
        if len(cand) == 0:
            continue
        ref = lo + int(cand[-1])
        after = np.flatnonzero(good[e:])
        end = e + int(after[0]) if len(after) else T - 1
        sl = slice(ref, end + 1)
        anchors = np.where(fitted[sl, None] & known[sl, None], P[sl], np.nan)
        motion = np.where((~fitted[sl] & known[sl])[:, None], P[sl], np.nan)
        track = fuse_track(anchors, motion, **fuse)
        shape = kp[ref] - P[ref]  # (6, 3) the hand about its palm at the onset
        stop = min(e, end + 1)
        turn = np.zeros(stop - ref)
        if palm_dir is not None and view_axis is not None and np.isfinite(palm_dir[ref]).all():
            ax = np.asarray(view_axis, dtype=np.float64)[ref:stop]
            ax = ax / np.linalg.norm(ax, axis=1, keepdims=True)
            ang = _turn(np.asarray(palm_dir[ref], np.float64), np.asarray(palm_dir, np.float64)[ref:stop], ax)
            ok = np.isfinite(ang)
            if ok.sum() >= 2:
                ang = np.unwrap(np.interp(np.arange(len(ang)), np.flatnonzero(ok), ang[ok]))
                turn = np.array([np.median(ang[max(0, i - turn_window):i + turn_window + 1]) for i in range(len(ang))])
                turn -= turn[0]
        for t in range(ref + 1, stop):
            sh = shape if turn[t - ref] == 0 else _rotate(shape, ax[t - ref], turn[t - ref])
            kp[t] = track[t - ref] + sh
            carried[t] = True
    return kp.astype(np.float32), carried
