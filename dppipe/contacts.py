"""Fingertip contact labels: automatic proposals, intervals, import/export, agreement metrics.

A contact label is a (T, 5) uint8 array in finger order [thumb, index, middle, ring, pinky]: 1 where
that fingertip touches the target object (the object to be grasped, the first of the objects
artifact's `names`). The paper has a person label these (about 10 s per demonstration) and notes they
can be inferred from fingertip-object proximity; `propose_contacts` does that inference and the
annotator (dppipe.annotate) lets a person correct it.

The proposal, per frame and fingertip:

1. distance: the mean distance from the fingertip keypoint to its k nearest target points, so one
   stray point from a noisy mask cannot make a contact on its own; depth-lifted points cover only the
   side the camera sees and the hand hides the part it touches, so the object as first seen is
   carried along by registering it to each frame (`track_template`) and a mirrored back side is added
   (`complete_back`), or fingertips on the hidden parts would never touch it;
2. hysteresis: contact starts when that distance falls below `on_m` and ends only when it rises
   above `off_m` (>= on_m), so a fingertip hovering at the threshold does not flicker;
3. gaps and occlusion: frames without the hand hold the previous state for at most `max_gap_frames`,
   frames with the hand but without the target (a holding hand hides what it holds) for at most
   `max_hidden_frames`; in frames where the target is only partly seen its points miss the part under
   the fingers, so a contact then ends only once the fingertip is an object diameter further away;
4. durations: off-gaps shorter than `min_off_frames` between two contacts are filled, then contacts
   shorter than `min_on_frames` are dropped.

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


def _kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising |R A + t - B| over paired rows."""
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def track_template(
    points: np.ndarray, ref_fraction: float = 0.3, iters: int = 8, accept_m: float = 0.006, min_points: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """The object as first seen, carried through the episode: its parts hidden later come back.

    Fingers touching an object hide the part they touch, and a hand moving it hides more. The template
    is the widest view of the object in the first `ref_fraction` of the frames it is seen in (usually at
    rest, before the hand arrives); every frame's visible points are registered to it by rigid ICP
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
                Rf, tf = _kabsch(tmpl[idx[keep]], cur[keep])
            d, _ = tree.query((cur - tf) @ Rf)
            if np.median(d) < accept_m:
                R, t = Rf, tf
                out[f] = tmpl @ R.T + t
                ok[f] = True
    return out, ok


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


def _runs(col: np.ndarray) -> list[tuple[int, int]]:
    """Half-open [start, stop) runs of True in a 1-D bool array."""
    padded = np.concatenate([[False], col.astype(bool), [False]])
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return [(int(s), int(e)) for s, e in zip(edges[0::2], edges[1::2])]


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


def propose_contacts(
    keypoints: np.ndarray,
    points: np.ndarray,
    points_valid: np.ndarray | None = None,
    hand_valid: np.ndarray | None = None,
    *,
    on_m: float = 0.03,
    off_m: float = 0.04,
    k: int = 4,
    min_on_frames: int = 3,
    min_off_frames: int = 3,
    max_gap_frames: int = 5,
    max_hidden_frames: int = 90,
    occluded_below: float = 0.5,
    template: bool = True,
    back: bool = True,
    camera: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Contact proposals for one episode and one target object.

    `template`: add the object as first seen, registered to each frame (`track_template`), so that the
    parts the hand hides still count. `back`: then complete the unseen back side (`complete_back`, with
    camera centres `camera`).
    A frame whose visible object size (the geometric mean of its half-extents) is below `occluded_below`
    times the episode's usual size (90th percentile) counts as occluded: a contact then ends only once
    the fingertip is an object diameter further away than `off_m`. Frames without the object but with
    the hand hold the state for up to `max_hidden_frames`.
    Returns (contacts (T, 5) uint8, distance (T, 5) float64 with NaN where unseen).
    """
    T = np.asarray(keypoints).shape[0]
    pts = np.asarray(points, dtype=np.float64)
    if points_valid is not None:
        pts = np.where(np.asarray(points_valid, bool)[:, None, None], pts, np.nan)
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
    hidden = hand_ok & ~seen
    if template:
        pts = np.concatenate([pts, track_template(pts)[0]], axis=1)
    if back:
        pts = complete_back(pts, camera)
    dist = fingertip_distances(kp, pts, None, hand_valid, k=k)
    on = hysteresis(dist, on_m, off_m, max_gap_frames=max_gap_frames, hidden=hidden, max_hidden_frames=max_hidden_frames,
                    occluded=occluded, occluded_off_m=occluded_off)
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
