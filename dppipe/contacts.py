"""Fingertip contact labels: automatic proposals, intervals, import/export, agreement metrics.

A contact label is a (T, 5) uint8 array in finger order [thumb, index, middle, ring, pinky]: 1 where
that fingertip touches the target object (the object to be grasped, the first of the objects
artifact's `names`). The paper has a person label these (about 10 s per demonstration) and notes they
can be inferred from fingertip-object proximity; `propose_contacts` does that inference and the
annotator (dppipe.annotate) lets a person correct it.

The proposal:

1. the object: frames whose points jump away and back (a mask that slipped) are dropped
   (`drop_jumps`); depth-lifted points cover only the side the camera sees and the hand hides the part it
   touches, so the object as first seen is carried along by registering it to each frame
   (`track_template`); where it is neither tracked nor well seen (a holding hand hides what it holds)
   it is put where it must be, at rest or carried with the hand (`follow_hand`); a mirrored back side
   is added (`complete_back`), or fingertips on the hidden parts would never touch it;
2. distance: per frame and fingertip, the mean distance to its k nearest object points, so one stray
   point from a noisy mask cannot make a contact on its own;
3. the grasp of a pick-and-place (the default, `hold_interval`): an object lies still until a hand
   takes it and where the hand put it afterwards, and both resting views are seen well while the hand
   is away; the hand is usually seen as it arrives, though often lost while it holds (its closed
   fingers hide it). The grasp runs from the hand's arrival at the object as first seen to its
   fingertips leaving the object where it ends up (where the hand is seen letting go; else the median
   of the hand's arrival there and two more release cues: the hand seen again, the object settled at
   its place), whatever the tracker did in between; frames inside it without a tracked hand take its
   labels (the stage flags them as `inferred`). Where this does not
   describe the episode (the object did not move, the hand never reached it), grasps are found as
   before (`grasp_contacts`): where three fingertips are near the object or the object moves with the
   hand;
   either way a finger touches through a grasp if its median distance over the grasp is small and it is
   not folded into the palm (a finger that takes no part in a grasp is curled out of the way, often
   still near the object), judged on the frames where the hand tracker is confident
   (`finger_confidence`), in a pick-and-place where the object itself is seen (`finger_object_seen`)
   and, optionally, that finger is seen (`finger_visible`, the tracker's
   `finger_visibility`; off by default, see `trusted_frames`); a finger without such frames is taken
   to touch. Fingertip keypoints are
   worst exactly while they touch (the hand hides them), so one decision per finger and grasp is
   steadier than one per frame;
4. or frame by frame (`grasp: false`, for well-tracked hands): hysteresis (contact starts below
   `on_m`, ends above `off_m`), gaps without the hand or the object held for a while (`hysteresis`),
   short contacts and breaks removed (`enforce_durations`).

Intervals are half-open frame ranges `[start, stop)` per finger. Files: JSON
(`{"format": "dppipe.contacts/1", "episodes": {NAME: {"n_frames": T, "intervals": {finger: [[s, e]]}}}}`)
or CSV (header `episode,finger,start,stop`).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from dppipe.errors import ConfigError
from dppipe.vision.handmodel import kabsch, runs as _runs

FINGERS = ("thumb", "index", "middle", "ring", "pinky")
"""Finger order of the contact columns; keypoint column i + 1 is fingertip i."""

FORMAT = "dppipe.contacts/1"

Intervals = dict[str, list[tuple[int, int]]]
"""finger name -> sorted, disjoint, non-touching half-open [start, stop) frame ranges."""


# --- proposals ---------------------------------------------------------------------------------------


def fingertip_distances(
    keypoints: np.ndarray,
    points: np.ndarray,
    points_valid: np.ndarray | None = None,
    hand_valid: np.ndarray | None = None,
    k: int = 4,
) -> np.ndarray:
    """Mean distance from each fingertip to its `k` nearest object points.

    keypoints: (T, 6, 3) [wrist, five fingertips], NaN where not tracked.
    points: (T, N, 3) one object's points, NaN where invalid.
    points_valid: (T,) bool, optional; hand_valid: (T,) bool, optional.
    Returns (T, 5) float64, NaN where the hand or fewer than k finite points were seen.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[1:] != (6, 3):
        raise ValueError(f"keypoints must be (T, 6, 3), got {kp.shape}")
    if pts.ndim != 3 or pts.shape[2] != 3 or pts.shape[0] != kp.shape[0]:
        raise ValueError(f"points must be (T, N, 3) with T = {kp.shape[0]}, got {pts.shape}")
    n = pts.shape[1]
    if not 1 <= k <= n:
        raise ValueError(f"k must be in 1..{n} (points per object), got {k}")
    T = kp.shape[0]
    out = np.empty((T, 5), dtype=np.float64)
    for a in range(0, T, 256):  # blocks keep the (B, 5, N, 3) differences small
        tips = kp[a : a + 256, 1:6]  # (B, 5, 3)
        diff = tips[:, :, None, :] - pts[a : a + 256, None, :, :]  # (B, 5, N, 3)
        d = np.sqrt((diff * diff).sum(-1))  # (B, 5, N), NaN where either side is NaN
        d = np.where(np.isfinite(d), d, np.inf)
        nearest = np.partition(d, k - 1, axis=-1)[..., :k]  # (B, 5, k) the k smallest, unordered
        out[a : a + 256] = nearest.mean(-1)
    out[~np.isfinite(out)] = np.nan
    if points_valid is not None:
        out[~np.asarray(points_valid, dtype=bool)] = np.nan
    if hand_valid is not None:
        out[~np.asarray(hand_valid, dtype=bool)] = np.nan
    return out


def _frame_shape(p: np.ndarray):
    """One frame's points relative to the camera (M, 3) -> (line of sight u, depths along it, the two
    principal half-extents across it (narrow, wide), robust 95th percentiles)."""
    m = np.median(p, axis=0)
    u = m / max(np.linalg.norm(m), 1e-9)
    depth = p @ u
    lateral = p - depth[:, None] * u - (m - (m @ u) * u)  # (M, 3) across the line of sight, about the median
    _, _, vt = np.linalg.svd(lateral - lateral.mean(0), full_matrices=False)
    half = sorted(float(np.percentile(np.abs(lateral @ vt[i]), 95)) for i in range(2))
    return u, depth, half


def _cams(camera: np.ndarray | None, T: int) -> np.ndarray:
    return np.zeros((T, 3)) if camera is None else np.broadcast_to(np.asarray(camera, dtype=np.float64), (T, 3))


def visible_extent(points: np.ndarray, camera: np.ndarray | None = None) -> np.ndarray:
    """(T, N, 3) points -> (T, 2) the narrow and wide half-extents (m) across the line of sight; NaN
    where fewer than 3 points are seen."""
    pts = np.asarray(points, dtype=np.float64)
    cam = _cams(camera, pts.shape[0])
    out = np.full((pts.shape[0], 2), np.nan)
    for t in range(pts.shape[0]):
        good = np.isfinite(pts[t]).all(-1)
        if good.sum() >= 3:
            out[t] = _frame_shape(pts[t, good] - cam[t])[2]
    return out


def complete_back(points: np.ndarray, camera: np.ndarray | None = None) -> np.ndarray:
    """Add a mirrored back side to depth-lifted object points, which only cover the side the camera sees.

    A fingertip wrapped round the back of an object (the thumb opposite the index, the ring finger
    behind a bottle) is far from every visible point although it touches the object. Assuming the object
    is about as deep as its narrower visible width (true for balls, bottles, boxes), each visible point is
    reflected through a plane across the line of sight, as far behind the object's centre as the nearest
    surface is in front of it. The midpoints between each point and its image fill in the sides that
    the camera sees edge-on (a box's side faces); the ones that fall inside the object never bring a
    fingertip outside it closer than the surface would.

    points: (T, N, 3) NaN where invalid; camera: (T, 3) or (3,) camera centres in the same frame (default
    the origin: world = camera). Returns (T, 3N, 3): the points, their mirror images, the midpoints
    (NaN stays NaN).
    """
    pts = np.asarray(points, dtype=np.float64)
    T = pts.shape[0]
    cam = _cams(camera, T)
    back = np.full_like(pts, np.nan)
    for t in range(T):
        good = np.isfinite(pts[t]).all(-1)
        if good.sum() < 3:
            continue
        p = pts[t, good] - cam[t]  # (M, 3) relative to the camera
        u, depth, (narrow, _) = _frame_shape(p)
        centre_depth = float(np.percentile(depth, 5)) + narrow
        mirrored = p + (2.0 * (centre_depth - depth))[:, None] * u
        back[t, good] = mirrored + cam[t]
    return np.concatenate([pts, back, 0.5 * (pts + back)], axis=1)


def view_centres(points: np.ndarray, min_points: int = 1) -> np.ndarray:
    """(T, N, 3) points, NaN where invalid -> (T, 3): the median of each frame's valid points, NaN in
    frames with fewer than `min_points`."""
    pts = np.asarray(points, dtype=np.float64)
    good = np.isfinite(pts).all(-1)
    cent = np.full((pts.shape[0], 3), np.nan)
    for t in np.flatnonzero(good.sum(1) >= max(1, min_points)):
        cent[t] = np.median(pts[t][good[t]], axis=0)
    return cent


def drop_jumps(points: np.ndarray, jump_m: float = 0.05, window: int = 10) -> np.ndarray:
    """Drop frames whose points jumped away from where the object is just before and after.

    A mask that slips to something else for a few frames (the hand passing over the object, the table)
    puts the object's points centimetres away and back again; a real object, carried or not, moves
    smoothly. A frame whose points' median is more than `jump_m` from the running median of the medians
    over `window` frames either side is set to NaN.

    points: (T, N, 3) NaN where invalid. Returns a copy.
    """
    pts = np.asarray(points, dtype=np.float64).copy()
    T = pts.shape[0]
    cent = view_centres(pts, min_points=3)
    have = np.isfinite(cent).all(1)
    for t in np.flatnonzero(have):
        lo, hi = max(0, t - window), min(T, t + window + 1)
        near = cent[lo:hi][have[lo:hi]]
        if len(near) >= 3 and np.linalg.norm(cent[t] - np.median(near, axis=0)) > jump_m:
            pts[t] = np.nan
    return pts


def track_template(
    points: np.ndarray, ref_fraction: float = 0.3, iters: int = 8, accept_m: float = 0.006, min_points: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """The object as first seen, carried through the episode: its parts hidden later come back.

    Fingers touching an object hide the part they touch, and a hand moving it hides more. The template
    is the widest view of the object in the first `ref_fraction` of the frames it is seen in (usually at
    rest, before the hand arrives), among the views near its usual place (within half its usual size)
    and no more than 1.5 times its usual size (so a mask that jumped elsewhere for a frame is none); every frame's visible points are registered to it by rigid ICP
    (trimmed point-to-point, started from the neighbouring frame's pose) and the template is put where
    they say. A frame whose points do not fit (median residual above `accept_m`) gets none.

    points: (T, N, 3), NaN where invalid. Returns (template points per frame (T, M, 3) NaN where not
    tracked, tracked (T,) bool).
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    T = pts.shape[0]
    good = np.isfinite(pts).all(-1)  # (T, N)
    n = good.sum(1)
    seen = np.flatnonzero(n >= min_points)
    if len(seen) == 0:
        return np.full((T, 0, 3), np.nan), np.zeros(T, bool)
    extent = np.array([np.ptp(pts[t][good[t]], axis=0).max() if n[t] >= min_points else 0.0 for t in range(T)])
    early = seen[: max(1, int(len(seen) * ref_fraction))]
    # a mask that jumped to something else now and then (the hand, the table) is no template: only views
    # near the usual place and of about the usual size qualify
    cent = view_centres(pts[early])
    usual_c, usual_e = np.median(cent, axis=0), float(np.median(extent[early]))
    typical = (np.linalg.norm(cent - usual_c, axis=1) <= max(0.5 * usual_e, 0.01)) & (extent[early] <= 1.5 * usual_e)
    early = early[typical] if typical.any() else early
    ref = int(early[np.argmax(extent[early])])
    tmpl = np.unique(np.round(pts[ref][good[ref]], 4), axis=0)  # depth-lifted samples repeat pixels
    tree = cKDTree(tmpl)
    out = np.full((T, len(tmpl), 3), np.nan)
    ok = np.zeros(T, bool)
    for order in (range(ref, T), range(ref - 1, -1, -1)):
        R, t = np.eye(3), np.zeros(3)  # the pose of the last frame that fitted
        for f in order:
            if n[f] < min_points:
                continue
            cur = pts[f][good[f]]
            Rf, tf = R, t
            for _ in range(iters):
                d, idx = tree.query((cur - tf) @ Rf)  # current points in template coordinates
                keep = d <= np.percentile(d, 80)  # trimmed: parts the template never saw do not pull
                Rf, tf = kabsch(tmpl[idx[keep]], cur[keep])
            d, _ = tree.query((cur - tf) @ Rf)
            if np.median(d) < accept_m:
                R, t = Rf, tf
                out[f] = tmpl @ R.T + t
                ok[f] = True
    return out, ok


def hand_reference(keypoints: np.ndarray, hand_valid: np.ndarray | None = None) -> np.ndarray:
    """(T, 6, 3) keypoints -> (T, 3): a point that moves with the hand (the mean of its tracked
    keypoints), interpolated linearly over frames where the hand is lost (held at the ends); NaN
    everywhere if the hand is never seen."""
    kp = np.asarray(keypoints, dtype=np.float64)
    T = kp.shape[0]
    ok = np.isfinite(kp).all(-1)  # (T, 6)
    good = ok.all(1) if hand_valid is None else ok.all(1) & np.asarray(hand_valid, bool)
    ref = np.full((T, 3), np.nan)
    if not good.any():
        return ref
    ref[good] = kp[good].mean(1)
    idx = np.flatnonzero(good)
    for a in range(3):
        ref[:, a] = np.interp(np.arange(T), idx, ref[idx, a])
    return ref


def follow_hand(points: np.ndarray, seen: np.ndarray, hand_ref: np.ndarray, moved_m: float = 0.02) -> np.ndarray:
    """Fill frames where the object is not seen with where it must be: at rest, or carried by the hand.

    A holding hand often hides what it holds, from the grasp through the lift. An object does not move
    by itself: over a run of unseen frames it either stays where it was last seen, or the hand carried
    it (rigidly, translation only) for part of the run. If it reappears less than `moved_m` from where it
    was, it rested (the earlier view fills the first half of the run, the later one the second).
    Otherwise one of three stories explains the move, and the one whose seams fit best is taken:
    grasped during the run (at rest, then carried from the frame where the hand, brought back from the
    later view, reaches the earlier position), released during the run (the mirror image), or carried
    throughout. A run at the start or the end of the episode keeps the view next to it.

    points: (T, N, 3) NaN where invalid; seen: (T,) frames whose points to trust; hand_ref: (T, 3)
    (`hand_reference`). Returns a copy with the unseen frames filled (left NaN where nothing is known).
    """
    pts = np.asarray(points, dtype=np.float64).copy()
    seen = np.asarray(seen, bool)
    h = np.asarray(hand_ref, dtype=np.float64)
    T = pts.shape[0]
    if not seen.any():
        return pts
    have_hand = np.isfinite(h).all()
    for s, e in _runs(~seen):
        a, b = s - 1, e  # the last frame seen before the run, the first after it
        if a < 0:
            pts[s:e] = pts[b]
            continue
        if b >= T:
            pts[s:e] = pts[a]
            continue
        PA, PB = pts[a], pts[b]
        cA, cB = np.nanmean(PA, 0), np.nanmean(PB, 0)
        mid = (s + e) // 2
        if np.linalg.norm(cB - cA) < moved_m or not have_hand:
            pts[s:mid], pts[mid:e] = PA, PB
            continue
        hh = h[s:e]  # (n, 3)
        # grasped in the run: carried back from b, the object meets its resting place at frame g
        eg = np.linalg.norm(cB + hh - h[b] - cA, axis=1)
        # released in the run: carried on from a, it meets where it comes to rest at frame r
        er = np.linalg.norm(cA + hh - h[a] - cB, axis=1)
        # carried throughout: the hand's move explains the object's
        ec = float(np.linalg.norm((cB - cA) - (h[b] - h[a])))
        g, r = int(np.argmin(eg)), int(np.argmin(er))
        best = min((float(eg[g]), "grasp"), (float(er[r]), "release"), (ec, "carry"))[1]
        for i, t in enumerate(range(s, e)):
            if best == "grasp":
                pts[t] = PA if i < g else PB + (h[t] - h[b])
            elif best == "release":
                pts[t] = PA + (h[t] - h[a]) if i < r else PB
            else:
                pts[t] = PA + (h[t] - h[a]) if t < mid else PB + (h[t] - h[b])
    return pts


def carried_runs(centres: np.ndarray, window: int = 5, moved_m: float = 0.015, min_frames: int = 10,
                 hand_ref: np.ndarray | None = None, hand_tol: float = 1.5) -> list[tuple[int, int]]:
    """Half-open frame runs in which the object moves with the hand: a hand carries it.

    centres: (T, 3) the object's centre per frame, NaN where unknown. A frame counts as moving when the
    centre `window` frames later is more than `moved_m` from the one `window` frames earlier (so depth
    noise of a few millimetres per frame does not count). With `hand_ref` (T, 3) the hand's move over the
    same frames must not differ from the object's by more than `hand_tol` times the object's move (or
    `moved_m`): a hand moving away from the object or the other way does not carry it (a soft object
    settling after the put-down, a mask sliding off it). The tolerance is loose because the hand is
    often lost while it carries, and is then interpolated. Runs shorter than `min_frames` are dropped.
    """
    c = np.asarray(centres, dtype=np.float64)
    T = c.shape[0]
    moving = np.zeros(T, bool)
    if T > 2 * window:
        dc = c[2 * window :] - c[: T - 2 * window]
        step = np.linalg.norm(dc, axis=1)
        ok = np.nan_to_num(step, nan=0.0) > moved_m
        if hand_ref is not None:
            h = np.asarray(hand_ref, dtype=np.float64)
            dh = h[2 * window :] - h[: T - 2 * window]
            apart = np.linalg.norm(dh - dc, axis=1)
            ok &= np.nan_to_num(apart, nan=np.inf) <= np.maximum(moved_m, hand_tol * step)
        moving[window : T - window] = ok
    return [(s, e) for s, e in _runs(moving) if e - s >= min_frames]


def hysteresis(
    distance: np.ndarray,
    on_m: float,
    off_m: float,
    max_gap_frames: int = 5,
    hidden: np.ndarray | None = None,
    max_hidden_frames: int = 0,
    occluded: np.ndarray | None = None,
    occluded_off_m: float | None = None,
) -> np.ndarray:
    """(T, F) distances -> (T, F) bool: on below `on_m`, off above `off_m`, gaps held for a while.

    A run of NaN frames keeps the state it started in if at most `max_gap_frames` of its frames are
    plain gaps (the hand not tracked) and at most `max_hidden_frames` are `hidden` (T,) frames (the hand
    tracked, the object not seen: a hand holding an object often hides it); a longer run is off, and so
    is the state after it. In `occluded` (T,) frames the object is only partly seen, so distances are too
    large: a contact then ends only above `occluded_off_m`.
    """
    if off_m < on_m:
        raise ValueError(f"off_m ({off_m}) must be >= on_m ({on_m})")
    d = np.asarray(distance, dtype=np.float64)
    T, F = d.shape
    hid = np.zeros(T, bool) if hidden is None else np.asarray(hidden, bool)
    occ = np.zeros(T, bool) if occluded is None else np.asarray(occluded, bool)
    off_occ = off_m if occluded_off_m is None else max(off_m, occluded_off_m)
    out = np.zeros((T, F), dtype=bool)
    for f in range(F):
        state = False
        t = 0
        while t < T:
            x = d[t, f]
            if np.isnan(x):
                stop = t
                while stop < T and np.isnan(d[stop, f]):
                    stop += 1
                n_hidden = int(hid[t:stop].sum())
                if stop - t - n_hidden <= max_gap_frames and n_hidden <= max_hidden_frames:
                    out[t:stop, f] = state
                else:
                    state = False
                t = stop
                continue
            state = x < (off_occ if occ[t] else off_m) if state else x < on_m
            out[t, f] = state
            t += 1
    return out


def enforce_durations(labels: np.ndarray, min_on_frames: int = 1, min_off_frames: int = 0) -> np.ndarray:
    """Fill interior off-gaps shorter than `min_off_frames`, then drop contacts shorter than `min_on_frames`."""
    lab = np.asarray(labels).astype(bool).copy()
    for f in range(lab.shape[1]):
        runs = _runs(lab[:, f])
        for (_, e0), (s1, _) in zip(runs, runs[1:]):
            if s1 - e0 < min_off_frames:
                lab[e0:s1, f] = True
        for s, e in _runs(lab[:, f]):
            if e - s < min_on_frames:
                lab[s:e, f] = False
    return lab


def rest_object(points: np.ndarray, frames: Iterable[int], camera: np.ndarray | None = None) -> np.ndarray:
    """The object at rest as seen in `frames` of (T, N, 3) points, its back side mirrored
    (`complete_back`): (M, 3) finite points (M = 0 if none)."""
    idx = list(frames)
    if not idx:
        return np.zeros((0, 3))
    pts = np.asarray(points, dtype=np.float64)[idx]
    cam = None if camera is None else _cams(camera, np.asarray(points).shape[0])[idx]
    r = complete_back(pts, cam).reshape(-1, 3)
    return r[np.isfinite(r).all(1)]


def hold_interval(
    keypoints: np.ndarray,
    points: np.ndarray,
    hand_valid: np.ndarray | None = None,
    camera: np.ndarray | None = None,
    *,
    fingers: int = 2,
    k: int = 4,
    arrive_m: float = 0.01,
    reach_m: float = 0.06,
    moved_m: float = 0.03,
    rest_frames: int = 5,
    min_points: int = 30,
    release_cues: bool = True,
    lost_frames: int = 5,
    confidence: np.ndarray | None = None,
    min_confidence: float = 0.0,
) -> tuple[int, int] | None:
    """The pick-and-place grasp from where the hand meets the object at rest until it puts it down.

    An object stays where it lies until a hand takes it, and lies where the hand put it afterwards; both
    resting views are seen well (at the start and the end of the episode, the hand away). The hand is
    often lost while it holds the object, and the object hidden or its mask slid onto the hand, but the
    hand is usually seen as it arrives. So: the object as first seen (its first `rest_frames`
    `typical_views`, at least `min_points` points each, back side mirrored) and as last seen where it
    ends up (the last typical views near where most of the later half of them put it); per frame the
    `fingers`-th nearest fingertip's k-nearest distance to each. The grasp starts at the first frame
    the hand comes within `arrive_m` of its closest approach to the first view, or, where the hand was
    lost for `lost_frames` or more frames just before that and was within `reach_m` when last seen,
    where it was lost (the fingers closing on an object hide the hand: it arrived in the gap). It ends
    where the fingertips leave the object at its place: the first frame after the hand's arrival there
    (the first frame, 10 or more after it was seen at the object, within `arrive_m` of its closest
    approach to the last view) from which three seen frames in a row are further, when the hand is seen
    (with `confidence` (T,) or (T, 5), at least `min_confidence`) from its arrival there to then
    without a gap of `lost_frames`; the contact lasts until the fingers have opened, well after the
    object settled. Otherwise it ends at the median of three release cues (`release_cues`; else the
    first alone): the hand's arrival at the place, the frame the hand is seen again after it was lost
    holding the object, and the first view of the object settled at its final place.

    Returns half-open (start, stop), or None where this does not describe the episode: the object did
    not move (its views' centres within `moved_m`), the hand never came within `reach_m` of it (twice
    that of where it ends up), or the views are missing.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    T = kp.shape[0]
    hand_ok = np.isfinite(kp).all((1, 2))
    if hand_valid is not None:
        hand_ok &= np.asarray(hand_valid, bool)
    typical = typical_views(pts, camera, min_points)
    good = np.flatnonzero(typical)
    if len(good) < 2 * rest_frames:
        return None
    cent = view_centres(pts)  # used at the typical views only
    # where the object ends up: where most of the later half of its views put it (a mask that slides onto
    # the retreating hand in the last frames is no final view)
    late = good[len(good) // 2 :]
    size = float(np.median(np.nanmax(np.abs(pts[good] - cent[good][:, None]), axis=(1, 2))))
    placed = late[np.linalg.norm(cent[late] - np.median(cent[late], axis=0), axis=1) <= max(0.02, size)]
    first_frames, last_frames = good[:rest_frames], placed[-rest_frames:]
    if len(last_frames) < rest_frames:
        return None
    first = rest_object(pts, first_frames, camera)
    last = rest_object(pts, last_frames, camera)
    if len(first) < k or len(last) < k:
        return None
    c0, c1 = np.median(cent[first_frames], axis=0), np.median(cent[last_frames], axis=0)
    if np.linalg.norm(c1 - c0) < moved_m:
        return None

    def near(view: np.ndarray) -> np.ndarray:
        d = fingertip_distances(kp, np.broadcast_to(view, (T,) + view.shape), None, hand_valid, k=k)
        return np.sort(np.where(np.isfinite(d), d, np.inf), axis=1)[:, min(fingers, 5) - 1]

    d0 = near(first)
    if not np.isfinite(d0).any() or d0.min() > reach_m:
        return None
    seen_at = int(np.argmax(d0 <= d0.min() + arrive_m))  # the first frame the hand is seen arrived
    start = seen_at
    # a hand lost as it closed in on the object (the closing fingers hide it) and seen again arrived
    # there arrived during the gap
    lost_from = _lost_before(hand_ok, seen_at, lost_frames)
    if lost_from is not None and lost_from > 0 and d0[lost_from - 1] <= reach_m:
        start = lost_from
    d1 = near(last)
    d1[: min(T, seen_at + 10)] = np.inf
    if not np.isfinite(d1).any() or d1.min() > 2 * reach_m:
        return None
    thr = float(d1.min()) + arrive_m
    placed_at = int(np.argmax(d1 <= thr))
    # the hand lets go where its fingertips leave the object at its place: measurable where the hand is
    # seen (and, with `confidence`, confidently) from its arrival there until it has left
    sure = hand_ok.copy()
    if confidence is not None and min_confidence > 0:
        c = np.nan_to_num(np.asarray(confidence, np.float64), nan=0.0)
        sure &= (c if c.ndim == 1 else c.min(1)) >= min_confidence  # (T, 5) per finger: all of them
    gone = _departure(np.where(sure, d1, np.inf), placed_at, thr)
    if sure[placed_at] and _lost_before(sure, placed_at, lost_frames) is None and gone < T and \
            max((e - s for s, e in _runs(~sure[placed_at:gone])), default=0) < lost_frames:
        return (start, gone) if gone > start else None
    stops = [placed_at]
    if release_cues:
        stops += _release_cues(cent, hand_ok, seen_at, c1, moved_m, typical)
    stop = int(round(float(np.median(stops))))
    return (start, stop) if stop > start else None


def _departure(d: np.ndarray, after: int, thr: float, run: int = 3) -> int:
    """The first frame from `after` on where the hand is seen beyond `thr` (d: per-frame distance, inf
    where the hand is not seen) and the next `run` - 1 frames it is seen in are too; the episode's end
    where it never leaves."""
    seen = np.flatnonzero(np.isfinite(d))
    seen = seen[seen >= after]
    beyond = d[seen] > thr
    for i in range(len(seen)):
        if beyond[i : i + run].all():
            return int(seen[i])
    return len(d)


def _lost_before(hand_ok: np.ndarray, frame: int, lost_frames: int) -> int | None:
    """The first frame of the run of `lost_frames` or more frames without the hand that ends just
    before `frame`; None where the hand was seen in the frame before it or the run is shorter."""
    f = frame - 1
    while f >= 0 and not hand_ok[f]:
        f -= 1
    return f + 1 if frame - 1 - f >= max(1, lost_frames) else None


def typical_views(points: np.ndarray, camera: np.ndarray | None = None, min_points: int = 30) -> np.ndarray:
    """(T,) bool: frames where the object is seen as it usually is: at least `min_points` points and both
    half-extents across the line of sight within 0.5-1.5 times their medians over the episode. A mask that
    slid onto the hand or the table, or a view the hand half hides, is none."""
    pts = np.asarray(points, dtype=np.float64)
    ok = np.isfinite(pts).all(-1).sum(1) >= min_points
    if not ok.any():
        return ok
    ext = visible_extent(np.where(ok[:, None, None], pts, np.nan), camera)
    usual = np.median(ext[ok], axis=0)
    with np.errstate(invalid="ignore"):
        return ok & (ext >= 0.5 * usual).all(1) & (ext <= 1.5 * usual).all(1)


def _release_cues(cent: np.ndarray, hand_ok: np.ndarray, start: int, c_last: np.ndarray, moved_m: float,
                  well: np.ndarray) -> list[int]:
    """Two more frames where a hand lets go of an object it put down (see `hold_interval`): where the hand,
    lost while it held the object (its closed fingers hide it), is seen again for 3 frames or more (an open
    hand is easy to see), and the first `well` view of the object at its final place (within `moved_m` +
    1 cm of `c_last`) from which 80% or more of the later views are there too. `cent`: the object's
    per-frame centres (`view_centres`)."""
    T = cent.shape[0]
    out = []
    lost = 0
    for f in range(start + 10, T):
        if not hand_ok[f]:
            lost += 1
        elif lost >= 5 and hand_ok[f : f + 3].all():
            out.append(f)
            break
    frames = np.flatnonzero(well[start + 10 :]) + start + 10
    there = np.linalg.norm(cent[frames] - c_last, axis=1) <= moved_m + 0.01
    # the first view at the final place after which (nearly) every view is there too
    later = np.cumsum(there[::-1])[::-1] / np.arange(len(there), 0, -1) if len(there) else there
    settled = there & (later >= 0.8)
    if settled.any():
        out.append(int(frames[np.argmax(settled)]))
    return out


LOST_HAND_FRAMES = 15
"""grasp_contacts: frames either side of a grasp that judge a finger the hand tracker lost all through it."""


def grasp_contacts(
    distance: np.ndarray,
    carried: list[tuple[int, int]],
    on_m: float,
    off_m: float,
    finger_m: float,
    max_gap_frames: int = 5,
    hidden: np.ndarray | None = None,
    max_hidden_frames: int = 0,
    gap_frames: int = 10,
    min_frames: int = 10,
    fingers: int = 1,
    curl: np.ndarray | None = None,
    curl_below: float = 0.0,
) -> np.ndarray:
    """Contacts per grasp rather than per frame, for fingertips tracked too poorly to judge frame by frame.

    A hand closing on an object hides its own fingertips, so their keypoints are worst exactly while
    they touch (on synthesized pick-and-place, extracted fingertips are 3-8 cm off during grasps and
    about 1 cm off elsewhere); the hand as a whole is tracked better than any one fingertip. A grasp is
    a run of frames in which `fingers` fingertips are near the object (hysteresis with `on_m` /
    `off_m` on the `fingers`-th smallest of the five distances: one fingertip brushing past is no
    grasp), or the object moves (`carried` runs: only a hand moves it); a grasp ends only once the
    distance has stayed beyond `off_m` for `gap_frames` frames, breaks shorter than `gap_frames` are
    closed and grasps shorter than `min_frames` dropped (a carry is a grasp even with the hand lost all
    through it; its fingers are then judged on `LOST_HAND_FRAMES` frames either side as well). Each
    finger then touches through the whole grasp if its median distance over the grasp is below
    `finger_m`, unless it is
    curled in: its median `curl` (T, F) over the grasp (`finger_curl`: the fingertip's distance from
    the wrist over its usual, extended one) below `curl_below` while its median distance is not below
    `on_m`. A fingertip folded into the palm holds nothing but what lies in the palm, and a finger
    that takes no part in a grasp is folded out of the way, often still within centimetres of the
    object; one wrapped round a small object is curled too, but then lies on it.

    distance: (T, F) NaN where unknown. Returns (T, F) bool.
    """
    d = np.asarray(distance, dtype=np.float64)
    T, F = d.shape
    srt = np.sort(np.where(np.isfinite(d), d, np.inf), axis=1)[:, min(fingers, F) - 1]
    nearest = np.where(np.isfinite(srt), srt, np.nan)  # the fingers-th nearest fingertip's distance
    phase = hysteresis(nearest[:, None], on_m, off_m, max_gap_frames=max_gap_frames, hidden=hidden,
                       max_hidden_frames=max_hidden_frames)[:, 0]
    # a grasp ends only where the fingertips stay beyond off_m for gap_frames frames in a row (unknown
    # frames count as beyond): one frame of a badly tracked fingertip or a lost object does not end it,
    # nor does the need to come within on_m again
    beyond = ~(nearest <= off_m)
    for s, e in _runs(phase):
        t, run = e, 0
        while t < T and run < gap_frames:
            run = run + 1 if beyond[t] else 0
            t += 1
        phase[e : t - run] = True
    for s, e in carried:
        phase[s:e] = True
    phase = enforce_durations(phase[:, None], min_on_frames=min_frames, min_off_frames=gap_frames)[:, 0]
    return finger_decisions(d, _runs(phase), finger_m, on_m, curl, curl_below)


def finger_decisions(
    distance: np.ndarray,
    grasps: list[tuple[int, int]],
    finger_m: float,
    on_m: float,
    curl: np.ndarray | None = None,
    curl_below: float = 0.0,
    trusted: np.ndarray | None = None,
    around: int = LOST_HAND_FRAMES,
) -> np.ndarray:
    """Which fingers take part in each grasp, from the evidence pooled over it (see `grasp_contacts`):
    a finger touches through the whole grasp if its median distance over the grasp's frames where it is
    seen is below `finger_m`, unless it is curled in (median `curl` below `curl_below`) short of `on_m`.
    A finger never seen in a grasp is judged on `around` frames either side; never seen there
    either, it is taken to touch (most fingers of a grasping hand do).

    distance: (T, F) NaN where unknown; grasps: half-open frame runs; trusted: (T,) or (T, F) bool, the
    frames (per finger) whose distances count (default all). Returns (T, F) bool.
    """
    d = np.asarray(distance, dtype=np.float64)
    T, F = d.shape
    if trusted is not None:  # (T,) per frame or (T, F) per finger
        tr = np.asarray(trusted, bool)
        d = np.where(tr[:, None] if tr.ndim == 1 else tr, d, np.nan)
    out = np.zeros((T, F), bool)
    for s, e in grasps:
        for f in range(F):
            a, b = s, e
            if np.isfinite(d[s:e, f]).sum() < 3:  # the hand lost all through the grasp: how it came and went
                a, b = max(0, s - around), min(T, e + around)
            x = d[a:b, f][np.isfinite(d[a:b, f])]
            if len(x) and float(np.median(x)) >= finger_m:
                continue
            if len(x) and curl is not None and curl_below > 0 and float(np.median(x)) >= on_m:
                c = curl[a:b, f][np.isfinite(curl[a:b, f])]
                if len(c) and float(np.median(c)) < curl_below:
                    continue
            out[s:e, f] = True
    return out


def finger_curl(keypoints: np.ndarray, hand_valid: np.ndarray | None = None, extended_pct: float = 90.0) -> np.ndarray:
    """(T, 6, 3) keypoints -> (T, 5): each fingertip's distance from the wrist over its usual extended
    distance (the `extended_pct` percentile over the episode's tracked frames): about 1 for an open
    finger, under 0.5 for one folded into the palm; NaN where the hand is not tracked."""
    kp = np.asarray(keypoints, dtype=np.float64)
    reach = np.linalg.norm(kp[:, 1:6] - kp[:, :1], axis=-1)  # (T, 5)
    if hand_valid is not None:
        reach[~np.asarray(hand_valid, bool)] = np.nan
    out = np.full_like(reach, np.nan)
    for f in range(5):
        x = reach[:, f][np.isfinite(reach[:, f])]
        if len(x):
            out[:, f] = reach[:, f] / max(float(np.percentile(x, extended_pct)), 1e-6)
    return out


DIGIT_CHAINS = ((1, 2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19, 20))
"""Joints of each digit [thumb, index, middle, ring, pinky], base to tip, in the 21-joint order."""


def finger_flexion(joints: np.ndarray) -> np.ndarray:
    """(T, 21, 3) joints -> (T, 5): each digit's summed bend (radians) along wrist -> base -> ... -> tip,
    the angles between consecutive bones; NaN where a joint is NaN.

    A finger that closes on an object stops where it meets it; one that finds nothing goes on folding
    to its joint limits (about 5 rad summed for a long finger) and takes no part in the grasp. Over a
    grasp's frames this separates the touching fingers exactly when the joints are right (synthesized
    pick-and-place, true joints: AUC 1.0 on seeds 0 and 100), but the tracked hand is lost or guessed
    through most of a grasp (bench/contacts.py `contact_flexion_auc`), so the proposal does not use it."""
    J = np.asarray(joints, dtype=np.float64)
    if J.ndim != 3 or J.shape[1:] != (21, 3):
        raise ValueError(f"joints must be (T, 21, 3), got {J.shape}")
    out = np.zeros((J.shape[0], len(DIGIT_CHAINS)))
    for f, chain in enumerate(DIGIT_CHAINS):
        pts = [J[:, 0]] + [J[:, j] for j in chain]
        for a, b, c in zip(pts, pts[1:], pts[2:]):
            u, v = b - a, c - b
            with np.errstate(invalid="ignore", divide="ignore"):
                cos = (u * v).sum(-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
            out[:, f] += np.arccos(np.clip(cos, -1.0, 1.0))
    return out


def trusted_frames(
    T: int,
    hand_confidence: np.ndarray | None = None,
    finger_confidence: float = 0.0,
    finger_visibility: np.ndarray | None = None,
    finger_visible: float = 0.0,
) -> np.ndarray | None:
    """The frames whose fingertip keypoints count as evidence of which fingers touch: (T,) or (T, 5)
    bool, or None for every frame.

    A frame counts where the hand's `hand_confidence` ((T,) or (T, 5); NaN = 0) is at least
    `finger_confidence` (0 = any) and, per finger, where its `finger_visibility` ((T, 5) 0..1, NaN = 0)
    is at least `finger_visible` (0 = visibility unused): a digit whose distal part does not look like
    skin is covered, and its keypoint is the tracker's guess.

    Measured on synthesized pick-and-place (bench/contacts.py, seed 100 and seed 0), inside the grasp
    the visibility does not follow the guess: the detector draws a hidden finger over the hand's own
    skin, so a high share there marks a fingertip tracked worse, not better (median fingertip error
    41 mm at a share >= 0.9 against 16 mm below 0.5 on seed 100), and it does not tell touching from
    non-touching fingers (`contact_visibility_auc`); outside grasps it does follow the error. Hence
    `finger_visible` defaults to 0 in the stage."""
    trusted = None
    if hand_confidence is not None and finger_confidence > 0:
        c = np.nan_to_num(np.asarray(hand_confidence, np.float64), nan=0.0)
        if c.shape not in ((T,), (T, len(FINGERS))):
            raise ConfigError(f"hand confidence has shape {c.shape}; expected ({T},) or ({T}, {len(FINGERS)})")
        trusted = c >= finger_confidence
    if finger_visibility is not None and finger_visible > 0:
        v = np.nan_to_num(np.asarray(finger_visibility, np.float64), nan=0.0)
        if v.shape != (T, len(FINGERS)):
            raise ConfigError(f"finger visibility has shape {v.shape}; expected ({T}, {len(FINGERS)})")
        seen = v >= finger_visible
        trusted = seen if trusted is None else (trusted[:, None] if trusted.ndim == 1 else trusted) & seen
    return trusted


def grasp_visibility(
    finger_visibility: np.ndarray, interval: tuple[int, int], hand_valid: np.ndarray | None = None
) -> np.ndarray:
    """(5,) each finger's median `finger_visibility` over the frames of `interval` where the hand was
    measured (valid, and not all five shares 0: the tracker writes 0 where it has no hand); NaN where
    there are none. A diagnostic of whether visibility tells the touching fingers (bench/contacts.py)."""
    v = np.asarray(finger_visibility, np.float64)
    s, e = interval
    ok = np.isfinite(v).all(1) & (v.sum(1) > 0)
    if hand_valid is not None:
        ok &= np.asarray(hand_valid, bool)
    x = v[s:e][ok[s:e]]
    return np.median(x, axis=0) if len(x) else np.full(v.shape[1], np.nan)


def propose_contacts(
    keypoints: np.ndarray,
    points: np.ndarray,
    points_valid: np.ndarray | None = None,
    hand_valid: np.ndarray | None = None,
    *,
    grasp: bool = True,
    grasp_on_m: float = 0.02,
    grasp_off_m: float = 0.035,
    grasp_fingers: int = 3,
    finger_m: float = 0.1,
    grasp_gap_frames: int = 6,
    grasp_min_frames: int = 10,
    carry_moved_m: float = 0.015,
    carry_hand_tol: float | None = 1.5,
    curl_below: float = 0.6,
    jump_m: float = 0.08,
    on_m: float = 0.03,
    off_m: float = 0.04,
    k: int = 4,
    min_on_frames: int = 3,
    min_off_frames: int = 3,
    max_gap_frames: int = 5,
    max_hidden_frames: int = 90,
    occluded_below: float = 0.5,
    occluded_hold: bool = True,
    template: bool = True,
    follow: bool = True,
    moved_m: float = 0.02,
    back: bool = True,
    hold: bool = True,
    hold_arrive_m: float = 0.01,
    hold_reach_m: float = 0.06,
    hold_moved_m: float = 0.03,
    onset_lag_frames: int = 0,
    release_lag_frames: int = 0,
    hold_lost_frames: int = 5,
    finger_confidence: float = 0.9,
    finger_object_seen: bool = True,
    finger_visible: float = 0.0,
    camera: np.ndarray | None = None,
    hand_confidence: np.ndarray | None = None,
    finger_visibility: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Contact proposals for one episode and one target object.

    The object: its points where valid, less frames whose points jump more than `jump_m` away from
    where the object is just before and after (`drop_jumps`, 0 = off); `template`: plus the object as first seen, registered to each
    frame (`track_template`), so that the parts the hand hides still count; `follow`: frames where it
    is neither tracked nor well seen (visible size, the geometric mean of its half-extents, below
    `occluded_below` times the episode's usual size) get it where it must be, at rest or carried by the
    hand (`follow_hand`, with `moved_m`); `back`: then the unseen back side (`complete_back`, with
    camera centres `camera`). Distances: the mean over the `k` nearest points, per fingertip.

    `grasp` (the default): contacts per grasp (`grasp_contacts`): a grasp is where the
    `grasp_fingers`-th nearest fingertip is within `grasp_on_m` (until it is beyond `grasp_off_m`) or
    the object moves with the hand (`carried_runs` with `carry_moved_m`, `carry_hand_tol`; None: any
    move counts); each finger touches through the grasp if its median distance over it is below
    `finger_m` and it is not curled into the palm (`finger_curl` below `curl_below`, 0 = no such check)
    short of `grasp_on_m` from the object. `hold` (the default with `grasp`): the grasp is first looked
    for as a pick-and-place from the resting object (`hold_interval` with `hold_arrive_m`, `hold_reach_m`,
    `hold_moved_m`, `hold_lost_frames`, and `hand_confidence` / `finger_confidence` for the release;
    `onset_lag_frames` / `release_lag_frames` shift its ends), the fingers judged on the grasp's frames
    (not the approach and retreat around it) whose `hand_confidence` ((T,), or (T, 5) per finger) is at
    least `finger_confidence` (all tracked frames without it), with `finger_object_seen` only where the
    object was seen itself (tracked or well seen, not put where it must be from the hand) and, per finger, whose `finger_visibility` ((T, 5), the hand tracker's
    share of the digit that looks like skin) is at least `finger_visible` (0 = visibility unused; see
    `trusted_frames`). Without `grasp`, contacts frame by frame: per finger
    hysteresis with `on_m` / `off_m` (`occluded_hold`: in occluded frames a contact ends only once the
    fingertip is an object diameter further away than `off_m`), then `enforce_durations`.
    Both: frames without the hand hold the state for up to `max_gap_frames`, frames with the hand but
    no object estimate for up to `max_hidden_frames`.
    Returns (contacts (T, 5) uint8, distance (T, 5) float64 with NaN where unseen).
    """
    T = np.asarray(keypoints).shape[0]
    pts = np.asarray(points, dtype=np.float64)
    if points_valid is not None:
        pts = np.where(np.asarray(points_valid, bool)[:, None, None], pts, np.nan)
    if jump_m > 0:
        pts = drop_jumps(pts, jump_m)
    ext = visible_extent(pts, camera)  # (T, 2)
    seen = np.isfinite(ext).all(1)
    size = np.sqrt(np.prod(ext, axis=1))
    occluded = np.zeros(T, bool)
    occluded_off = off_m
    if seen.any() and occluded_below > 0:
        usual = float(np.percentile(size[seen], 90))
        occluded = seen & (size < occluded_below * usual)
        occluded_off = off_m + 2.0 * float(np.percentile(ext[seen, 0], 90))  # + the object's usual diameter
    kp = np.asarray(keypoints, dtype=np.float64)
    hand_ok = np.isfinite(kp).all((1, 2)) if hand_valid is None else np.asarray(hand_valid, bool) & np.isfinite(kp).all((1, 2))
    # the object's whole shape where it is known (the template where it is tracked, else what is seen)
    whole, trusted = pts, seen & ~occluded
    if template:
        tmpl, tracked = track_template(pts)
        if tracked.any():
            # where the template does not fit but the object is well seen, what is seen places it
            own = seen & ~occluded & ~tracked
            whole = np.concatenate([tmpl, np.where(own[:, None, None], pts, np.nan)], axis=1)
            trusted = tracked | own
            occluded = occluded & ~tracked
    if follow:
        whole = follow_hand(whole, trusted, hand_reference(kp, hand_valid), moved_m=moved_m)
    obj = pts if whole is pts else np.concatenate([pts, whole], axis=1)
    known = np.isfinite(obj).all(-1).sum(1) >= 3
    hidden = hand_ok & ~known
    if back:
        obj = complete_back(obj, camera)
    dist = fingertip_distances(kp, obj, None, hand_valid, k=min(k, obj.shape[1]))
    held = None
    if grasp and hold:
        held = hold_interval(kp, pts, hand_valid, camera, fingers=2, k=k, arrive_m=hold_arrive_m,
                             reach_m=hold_reach_m, moved_m=hold_moved_m, lost_frames=hold_lost_frames,
                             confidence=hand_confidence, min_confidence=finger_confidence)
    if held is not None:
        s0, e0 = max(0, held[0] + onset_lag_frames), min(T, held[1] + release_lag_frames)
        evidence = trusted_frames(T, hand_confidence, finger_confidence, finger_visibility, finger_visible)
        if finger_object_seen:
            # a distance counts only where the object itself was seen (tracked or well seen), not put where
            # it must be from the hand (follow_hand): that would measure the hand against itself
            obj_seen = trusted if evidence is None else (trusted if evidence.ndim == 1 else trusted[:, None]) & evidence
            evidence = obj_seen
        trusted = evidence
        on = finger_decisions(dist, [(s0, e0)] if e0 > s0 else [], finger_m, grasp_on_m,
                              finger_curl(kp, hand_valid), curl_below, trusted, around=0)
    elif grasp:
        good = np.isfinite(whole).all(-1, keepdims=True)  # (T, M, 1)
        n = good.sum(1)
        centres = np.where(n > 0, np.where(good, whole, 0.0).sum(1) / np.maximum(n, 1), np.nan)  # (T, 3)
        runs = carried_runs(centres, moved_m=carry_moved_m, hand_ref=None if carry_hand_tol is None else
                            hand_reference(kp, hand_valid), hand_tol=carry_hand_tol or 0.0)
        on = grasp_contacts(dist, runs, grasp_on_m, grasp_off_m, finger_m,
                            max_gap_frames=max_gap_frames, hidden=hidden, max_hidden_frames=max_hidden_frames,
                            gap_frames=grasp_gap_frames, min_frames=grasp_min_frames, fingers=grasp_fingers,
                            curl=finger_curl(kp, hand_valid), curl_below=curl_below)
    else:
        on = hysteresis(dist, on_m, off_m, max_gap_frames=max_gap_frames, hidden=hidden,
                        max_hidden_frames=max_hidden_frames, occluded=occluded if occluded_hold else None,
                        occluded_off_m=occluded_off)
        on = enforce_durations(on, min_on_frames=min_on_frames, min_off_frames=min_off_frames)
    return on.astype(np.uint8), dist


# --- intervals -----------------------------------------------------------------------------------------


def to_intervals(contacts: np.ndarray) -> Intervals:
    """(T, 5) labels -> {finger: [(start, stop), ...]} with every finger present."""
    c = np.asarray(contacts)
    if c.ndim != 2 or c.shape[1] != len(FINGERS):
        raise ValueError(f"contacts must be (T, 5), got {c.shape}")
    return {name: _runs(c[:, i] != 0) for i, name in enumerate(FINGERS)}


def normalize_intervals(intervals: Mapping[str, Iterable[Iterable[int]]], where: str = "labels") -> Intervals:
    """Validate and canonicalise: all five fingers, sorted, overlapping or touching ranges merged.

    Two label sets that mark the same frames normalise to the same value (and so the same key).
    """
    unknown = sorted(set(intervals) - set(FINGERS))
    if unknown:
        raise ConfigError(f"{where}: unknown finger(s) {unknown}; fingers: {', '.join(FINGERS)}")
    out: Intervals = {}
    for name in FINGERS:
        ranges = []
        for item in intervals.get(name, []) or []:
            pair = list(item)
            if len(pair) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in pair):
                raise ConfigError(f"{where}: {name} interval {item!r} is not a pair of integer frames [start, stop)")
            s, e = int(pair[0]), int(pair[1])
            if s < 0 or e <= s:
                raise ConfigError(f"{where}: {name} interval [{s}, {e}) needs 0 <= start < stop")
            ranges.append((s, e))
        ranges.sort()
        merged: list[tuple[int, int]] = []
        for s, e in ranges:
            if merged and s <= merged[-1][1]:
                merged[-1] = (merged[-1][0], max(merged[-1][1], e))
            else:
                merged.append((s, e))
        out[name] = merged
    return out


def from_intervals(intervals: Mapping[str, Iterable[Iterable[int]]], n_frames: int, where: str = "labels") -> np.ndarray:
    """{finger: [(start, stop)]} -> (n_frames, 5) uint8; a range past the end is an error."""
    norm = normalize_intervals(intervals, where)
    out = np.zeros((n_frames, len(FINGERS)), dtype=np.uint8)
    for i, name in enumerate(FINGERS):
        for s, e in norm[name]:
            if e > n_frames:
                raise ConfigError(f"{where}: {name} interval [{s}, {e}) runs past the episode's {n_frames} frames")
            out[s:e, i] = 1
    return out


def labels_digest(intervals: Mapping[str, Iterable[Iterable[int]]]) -> str:
    """'sha256:<hex>' of the canonical JSON of the normalised intervals."""
    from dppipe.manifest import canonical_json, sha256_hex

    norm = normalize_intervals(intervals)
    # prefixed, so that nothing mistakes it for an artifact key
    return "sha256:" + sha256_hex(canonical_json({k: [list(r) for r in v] for k, v in norm.items()}))


# --- files ---------------------------------------------------------------------------------------------


def dumps_json(episodes: Mapping[str, np.ndarray]) -> str:
    """{episode: (T, 5) labels} -> the JSON interval format."""
    doc = {
        "format": FORMAT,
        "fingers": list(FINGERS),
        "episodes": {
            ep: {"n_frames": int(np.asarray(c).shape[0]), "intervals": {k: [list(r) for r in v] for k, v in to_intervals(c).items()}}
            for ep, c in sorted(episodes.items())
        },
    }
    return json.dumps(doc, indent=1) + "\n"


def dumps_csv(episodes: Mapping[str, np.ndarray]) -> str:
    """{episode: (T, 5) labels} -> CSV rows `episode,finger,start,stop` (stop exclusive)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["episode", "finger", "start", "stop"])
    for ep, c in sorted(episodes.items()):
        for finger, ranges in to_intervals(c).items():
            for s, e in ranges:
                w.writerow([ep, finger, s, e])
    return buf.getvalue()


def write_intervals(path: str | Path, episodes: Mapping[str, np.ndarray]) -> Path:
    """Write labels as intervals; the format follows the suffix (.json or .csv)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".json":
        text = dumps_json(episodes)
    elif suffix == ".csv":
        text = dumps_csv(episodes)
    else:
        raise ConfigError(f"{path}: unknown label file type '{suffix}'; use .json or .csv")
    try:
        path.write_text(text)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write labels: {exc}") from exc
    return path


def loads_json(text: str, where: str = "labels.json") -> dict[str, tuple[Intervals, int | None]]:
    """Parse the JSON interval format -> {episode: (intervals, n_frames or None)}."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{where}: not valid JSON: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ConfigError(f"{where}: expected a JSON object with \"format\": \"{FORMAT}\"")
    fingers = doc.get("fingers", list(FINGERS))
    if list(fingers) != list(FINGERS):
        raise ConfigError(f"{where}: fingers {fingers} differ from {list(FINGERS)}")
    eps = doc.get("episodes")
    if not isinstance(eps, dict):
        raise ConfigError(f"{where}: 'episodes' must map episode names to {{n_frames, intervals}}")
    out: dict[str, tuple[Intervals, int | None]] = {}
    for ep, entry in eps.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("intervals", {}), dict):
            raise ConfigError(f"{where}: episode '{ep}' must be an object with 'intervals'")
        extra = sorted(set(entry) - {"n_frames", "intervals"})
        if extra:
            raise ConfigError(f"{where}: episode '{ep}' has unknown keys {extra}; valid keys: intervals, n_frames")
        n = entry.get("n_frames")
        if n is not None and (not isinstance(n, int) or isinstance(n, bool) or n < 0):
            raise ConfigError(f"{where}: episode '{ep}' n_frames must be a non-negative integer, got {n!r}")
        ivs = normalize_intervals(entry.get("intervals", {}), f"{where}: episode '{ep}'")
        if n is not None:
            for finger, ranges in ivs.items():
                if ranges and ranges[-1][1] > n:
                    raise ConfigError(f"{where}: episode '{ep}' {finger} interval {list(ranges[-1])} runs past n_frames {n}")
        out[ep] = (ivs, n)
    return out


def loads_csv(text: str, where: str = "labels.csv") -> dict[str, tuple[Intervals, int | None]]:
    """Parse CSV rows `episode,finger,start,stop` -> {episode: (intervals, None)}."""
    rows = csv.reader(io.StringIO(text))
    header = next(rows, None)
    if header is None or [h.strip() for h in header] != ["episode", "finger", "start", "stop"]:
        raise ConfigError(f"{where}: first line must be the header 'episode,finger,start,stop', got {header}")
    raw: dict[str, dict[str, list[tuple[int, int]]]] = {}
    for lineno, row in enumerate(rows, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 4:
            raise ConfigError(f"{where}:{lineno}: expected 4 fields episode,finger,start,stop, got {row}")
        ep, finger, s, e = (c.strip() for c in row)
        if finger not in FINGERS:
            raise ConfigError(f"{where}:{lineno}: unknown finger '{finger}'; fingers: {', '.join(FINGERS)}")
        try:
            si, ei = int(s), int(e)
        except ValueError:
            raise ConfigError(f"{where}:{lineno}: start and stop must be integer frames, got {s!r}, {e!r}") from None
        if si < 0 or ei <= si:
            raise ConfigError(f"{where}:{lineno}: interval [{si}, {ei}) needs 0 <= start < stop")
        raw.setdefault(ep, {}).setdefault(finger, []).append((si, ei))
    return {ep: (normalize_intervals(ivs, f"{where}: episode '{ep}'"), None) for ep, ivs in raw.items()}


def read_intervals(path: str | Path) -> dict[str, tuple[Intervals, int | None]]:
    """Read a .json or .csv label file -> {episode: (intervals, n_frames or None)}."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".json", ".csv"):
        raise ConfigError(f"{path}: unknown label file type '{suffix}'; use .json or .csv")
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such label file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read labels: {exc}") from exc
    return loads_json(text, str(path)) if suffix == ".json" else loads_csv(text, str(path))


# --- labels in a store (the annotator's data side does the work) ---------------------------------------


def import_labels(store, proposals: Mapping[str, str] | None, path: str | Path) -> dict[str, str]:
    """Import a .csv/.json interval file as `origin: import` artifacts; {episode: key}. See dppipe.annotate.data."""
    from dppipe.annotate.data import import_labels as _import

    return _import(store, proposals, path)


def export_labels(store, proposals: Mapping[str, str] | None, path: str | Path, episodes: list[str] | None = None) -> Path:
    """Export each episode's current labels (newest review, else proposal) to a .csv/.json interval file."""
    from dppipe.annotate.data import export_labels as _export

    return _export(store, proposals, path, episodes)


# --- agreement -----------------------------------------------------------------------------------------


def f1_scores(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Frame-level F1 per finger and over all fingers (`all`, micro-averaged).

    A finger with no contact in either array scores 1.0 (full agreement).
    """
    p = np.asarray(pred).astype(bool)
    g = np.asarray(truth).astype(bool)
    if p.shape != g.shape or p.ndim != 2 or p.shape[1] != len(FINGERS):
        raise ValueError(f"pred and truth must both be (T, 5), got {p.shape} and {g.shape}")

    def f1(a: np.ndarray, b: np.ndarray) -> float:
        tp = int((a & b).sum())
        denom = int(a.sum()) + int(b.sum())
        return 1.0 if denom == 0 else 2.0 * tp / denom

    out = {name: f1(p[:, i], g[:, i]) for i, name in enumerate(FINGERS)}
    out["all"] = f1(p, g)
    return out


def edge_errors(pred: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    """Onset and offset errors in frames: each true contact is matched to the predicted one overlapping
    it most (per finger); errors are |start difference| and |stop difference|. Unmatched true contacts
    are counted, not averaged in."""
    p = np.asarray(pred).astype(bool)
    g = np.asarray(truth).astype(bool)
    onset, offset, missed, n_true = [], [], 0, 0
    for f in range(g.shape[1]):
        pruns = _runs(p[:, f])
        for s, e in _runs(g[:, f]):
            n_true += 1
            best, overlap = None, 0
            for ps, pe in pruns:
                ov = min(e, pe) - max(s, ps)
                if ov > overlap:
                    best, overlap = (ps, pe), ov
            if best is None:
                missed += 1
                continue
            onset.append(abs(best[0] - s))
            offset.append(abs(best[1] - e))
    return {
        "onset_mean": float(np.mean(onset)) if onset else float("nan"),
        "offset_mean": float(np.mean(offset)) if offset else float("nan"),
        "matched": len(onset),
        "missed": missed,
        "true_contacts": n_true,
    }
