"""Object segmentation through a video: first-frame prompts tracked by flow + GrabCut, or SAM3 video.

`prompted` (offline default). Each object starts from a prompt (a box and/or positive/negative clicks) on
its prompt frame: GrabCut inside a region around the prompt gives the first mask and a colour model
(HSV histograms of the object and of its surroundings). Then, frame by frame:

1. sparse Lucas-Kanade flow of corners inside the mask, checked forward-backward, gives a similarity
   transform (RANSAC) that warps the mask into the new frame;
2. GrabCut, initialised from the warped mask (probable foreground) and a band around it (probable
   background), with pixels the colour model is sure about pushed to their side, refines it;
   GrabCut may not drop at once a large part (15-50%) of the warped mask that the colour model favours
   unless those pixels changed along the flow (something came over them): its colour mixtures otherwise
   lose a face that shares the table's colours (a box's shaded side) for good. An object that did not
   move, with hardly a pixel changing around it, keeps its mask without a cut (at most 15 frames);
3. the result is accepted only if it agrees with the colour model, overlaps the warped mask and keeps a
   plausible area; otherwise the object is *lost* in that frame: its mask is empty and `valid` is False.
   A lost object is searched for again (colour back-projection in a window growing around its last
   position: the nearest blob whose colours match the object's, at stricter thresholds when a blob is
   merged with a similar neighbour; then its prompt-frame appearance) and picked up when a candidate passes the same tests, or, when GrabCut cannot refine it,
   a colour blob whose histogram matches the object's.

A frame that failed to decode gives every object an invalid, empty mask; tracking resumes from the last
good frame. Lost frames are never filled unless `fill_gaps > 0` is asked for, and filled frames are
flagged in `interpolated`.

`sam3`: transformers' Sam3VideoModel with one text query per object name and its own memory tracking;
for each name the highest-scoring instance on its first appearance is followed by its object id, and a
frame where that id has no mask is invalid.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from dppipe.errors import StageError

Progress = Callable[[float, str], None]


@dataclasses.dataclass
class PromptSpec:
    """A first-frame prompt in pixels (mirrors dppipe.io.sidecar.Prompt without depending on it)."""

    name: str
    box: tuple[float, float, float, float] | None = None
    points: Sequence[tuple[float, float]] = ()
    negative_points: Sequence[tuple[float, float]] = ()
    frame: int = 0

    @classmethod
    def from_prompt(cls, p) -> "PromptSpec":
        return cls(p.name, tuple(p.box) if p.box is not None else None, list(p.points), list(p.negative_points), p.frame)


@dataclasses.dataclass
class SegmentResult:
    masks: np.ndarray  # (T, K, H, W) uint8 {0, 1}
    valid: np.ndarray  # (T, K) bool
    interpolated: np.ndarray  # (T, K) bool: filled by `fill_gaps`, not observed
    score: np.ndarray  # (T, K) float32: colour-model agreement (prompted) or detector score (sam3); 0 if invalid
    names: list[str]

    def found(self) -> list[bool]:
        return [bool(v) for v in self.valid.any(axis=0)]


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    grabcut_iters_init: int = 5
    grabcut_iters_track: int = 2
    grabcut_max_px: int = 9000  # tracking GrabCut runs on at most this many pixels (larger crops are scaled)
    min_area_px: int = 30
    min_colour_score: float = 0.55  # mean P(object | colour) over the mask
    min_overlap: float = 0.3  # IoU of the refined mask with the flow-warped one
    area_ratio: tuple[float, float] = (0.3, 3.0)  # refined area / reference area
    band_px: int = 12  # width of the probable-background band around the warped mask
    search_growth: float = 1.6  # search window growth per lost frame (re-acquisition)
    bg_ring_px: tuple[int, int] = (4, 16)  # background colours are learnt in this ring around the mask
    bg_rate: float = 0.3  # how fast the background model follows the surroundings
    bg_keep: float = 0.3  # share of the prompt frame's surroundings kept in the background model for good
    colour_gate: float = 0.2  # GrabCut's pixels with P(object | colour) at or below this are dropped ...
    gate_edge_px: int = 1  # ... unless within this many pixels of one the colour model accepts (see `gate_by_colour`)
    exclude_skin: bool = True  # skin-coloured pixels are never the object, unless the object is skin-coloured
    search_colour: tuple[float, ...] = (0.6, 0.8, 0.9)  # re-acquisition: P(object | colour) thresholds tried
    accept_blob: bool = True  # re-acquisition: a colour blob GrabCut cannot refine is taken as it is
    blob_candidates: int = 8  # re-acquisition: the nearest blobs whose colours are compared with the object's
    min_similarity: float = 0.6  # re-acquisition: colour-histogram similarity a candidate needs
    min_template_score: float = 0.6  # re-acquisition by appearance: normalised correlation needed
    keep_colour: float = 0.5  # P(object | colour) of the pixels a refinement may not drop en masse
    max_drop: tuple[float, float] = (0.15, 0.5)  # a drop of them between these shares of the warped mask is
    # GrabCut's mistake; a larger one is the object changing or leaving, left to the acceptance tests
    static_change: float = 0.005  # share of changed pixels around an unmoved object below which it is static
    static_max: int = 15  # a static object is refined at least every this many frames
    same_gray: int = 12  # a pixel whose gray level moved by at most this along the flow was not covered
    # with a tracked hand (`hands` of segment_prompted):
    hand_margin_px: int = 4  # the hand mask grown by this much (keypoint error) where it is kept out
    hand_flow: bool = True  # corners on the (grown) hand are not used for the object's flow
    hand_cut: bool = False  # the hand is taken to be in front of the object: its pixels are cut out of the
    # mask, painted out of GrabCut's input, kept out of the colour model's background and of re-acquisition
    # blobs, and the object's part under it is carried in the tracker's state. Off by default: in the
    # synthesized grasps the fingers wrap round the object and much of the hand's outline lies behind it


# --- colour model ------------------------------------------------------------------------------------

_HB, _SB, _VB = 18, 16, 8


def _hsv_index(rgb: np.ndarray) -> np.ndarray:
    import cv2

    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    h = (hsv[..., 0].astype(np.int32) * _HB) // 180
    s = (hsv[..., 1].astype(np.int32) * _SB) // 256
    v = (hsv[..., 2].astype(np.int32) * _VB) // 256
    return (h * _SB + s) * _VB + v


def skin_mask(rgb: np.ndarray) -> np.ndarray:
    """Skin-coloured pixels (a fixed YCrCb box: 135 < Cr < 180, 85 < Cb < 135, Y > 60)."""
    import cv2

    ycc = cv2.cvtColor(rgb, cv2.COLOR_RGB2YCrCb)
    y, cr, cb = ycc[..., 0], ycc[..., 1], ycc[..., 2]
    return (cr > 135) & (cr < 180) & (cb > 85) & (cb < 135) & (y > 60)


# --- the tracked hand ---------------------------------------------------------------------------------

# the 20 bones of the 21-joint MediaPipe/OpenPose hand, and the joints that outline the palm
HAND_BONES = ((0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (9, 10), (10, 11), (11, 12),
              (13, 14), (14, 15), (15, 16), (0, 17), (17, 18), (18, 19), (19, 20), (5, 9), (9, 13))
PALM = (0, 1, 2, 5, 9, 13, 17)
DISTAL = (3, 4, 7, 8, 11, 12, 15, 16, 19, 20)  # beyond the thumb's MCP and the fingers' PIP joints


def hand_mask(joints_cam: np.ndarray, K: np.ndarray, size: tuple[int, int], finger_radius: float = 0.1,
              margin_px: int = 0, distal: bool = True) -> np.ndarray | None:
    """The pixels the hand covers in the (left) image, from its 21 joints in the camera frame (metres):
    a capsule along each bone, its radius `finger_radius` x the hand's palm length (wrist to middle-finger
    knuckle; a finger is about a fifth of the palm length wide) over the depth, and the palm polygon
    grown by the same radius; then dilated by `margin_px` (keypoint error). None when the joints are
    missing (NaN) or any lies behind the camera."""
    import cv2

    j = np.asarray(joints_cam, np.float64).reshape(21, 3)
    if not np.isfinite(j).all() or (j[:, 2] < 0.02).any():
        return None
    w, h = size
    palm = float(np.linalg.norm(j[9] - j[0]))
    if not palm > 0:
        return None
    uv = np.stack([K[0, 0] * j[:, 0] / j[:, 2] + K[0, 2], K[1, 1] * j[:, 1] / j[:, 2] + K[1, 2]], 1)
    r = finger_radius * palm * K[0, 0] / j[:, 2]  # pixels, per joint
    out = np.zeros((h, w), np.uint8)
    s = 4  # sub-pixel precision of cv2's drawing (2 fractional bits)
    q = lambda p: (int(round(p[0] * s)), int(round(p[1] * s)))  # noqa: E731
    for a, b in HAND_BONES:
        if not distal and b in DISTAL:
            continue
        rr = max(1, int(round(0.5 * (r[a] + r[b]))))
        cv2.line(out, q(uv[a]), q(uv[b]), 1, 2 * rr, cv2.LINE_8, shift=2)
    for i in range(21):
        if not distal and i in DISTAL:
            continue
        cv2.circle(out, q(uv[i]), max(1, int(round(r[i] * s))), 1, -1, cv2.LINE_8, shift=2)
    hull = cv2.convexHull(np.round(uv[list(PALM)] * s).astype(np.int32))
    cv2.fillConvexPoly(out, hull, 1, cv2.LINE_8, shift=2)
    rp = int(round(float(np.mean(r[list(PALM)]))))
    cv2.polylines(out, [hull], True, 1, max(1, 2 * rp), cv2.LINE_8, shift=2)
    m = out.astype(bool)
    return _dilate(m, margin_px) if margin_px > 0 else m


class ColourModel:
    """P(object | colour) from HSV histograms of object and surrounding pixels.

    Both histograms are blurred over neighbouring bins (small lighting changes), and the background one
    gets a floor of one count per bin, so a colour seen in neither counts as background, not object. The
    object's histogram stays the prompt frame's (no drift); the background's follows what surrounds the
    object (`update_background`), so a hand that comes close is learnt as background before it covers
    the object. A share `keep` of it stays the prompt frame's surroundings: the table is still there
    while the hand fills the object's surroundings, and a background that forgot it (0.7 per frame at
    `bg_rate` 0.3) lets a table that shares some of the object's colours become the object's when it
    is lost and searched for."""

    _MODE = ("wrap", "nearest", "nearest")  # hue is circular

    def __init__(self, idx: np.ndarray, fg: np.ndarray, bg: np.ndarray, keep: float = 0.0):
        self.hf = self._density(idx[fg], floor=0.0)
        self.hb = self._density(idx[bg], floor=1.0)
        self.keep = keep
        self._hb0 = self.hb  # the prompt frame's surroundings
        self._recent = self.hb  # what surrounded the object lately
        self._update()

    @classmethod
    def _density(cls, values: np.ndarray, floor: float) -> np.ndarray:
        from scipy.ndimage import gaussian_filter

        n = _HB * _SB * _VB
        c = np.bincount(values.ravel(), minlength=n).astype(np.float64).reshape(_HB, _SB, _VB)
        return ((gaussian_filter(c, 0.7, mode=cls._MODE) + floor) / max(c.sum() + floor * n, 1.0)).ravel()

    def _update(self) -> None:
        self.post = (self.hf / (self.hf + self.hb)).astype(np.float32)

    def update_background(self, values: np.ndarray, rate: float) -> None:
        if values.size < 50:
            return
        self._recent = (1 - rate) * self._recent + rate * self._density(values, floor=1.0)
        self.hb = self.keep * self._hb0 + (1 - self.keep) * self._recent
        self._update()

    def posterior(self, idx: np.ndarray) -> np.ndarray:
        return self.post[idx]

    def similarity(self, values: np.ndarray) -> float:
        """Bhattacharyya coefficient between the object's colour histogram and that of `values`."""
        if values.size == 0:
            return 0.0
        return float(np.sqrt(self.hf * self._density(values, floor=0.0)).sum())


# --- helpers -----------------------------------------------------------------------------------------


def _clip_box(x0, y0, x1, y1, w, h) -> tuple[int, int, int, int]:
    return int(max(0, np.floor(x0))), int(max(0, np.floor(y0))), int(min(w, np.ceil(x1))), int(min(h, np.ceil(y1)))


def _grow(box, frac: float, px: int, w: int, h: int):
    x0, y0, x1, y1 = box
    dx = (x1 - x0) * frac + px
    dy = (y1 - y0) * frac + px
    return _clip_box(x0 - dx, y0 - dy, x1 + dx, y1 + dy, w, h)


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    import cv2

    x, y, w, h = cv2.boundingRect(mask.astype(np.uint8))
    if w == 0 or h == 0:
        return None
    return x, y, x + w, y + h


def _bbox_mask(box, shape) -> np.ndarray:
    m = np.zeros(shape, bool)
    m[box[1] : box[3], box[0] : box[2]] = True
    return m


def _keep_components(mask: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Connected components of `mask` that touch `seed`; the largest one if none does."""
    import cv2

    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask.astype(bool)
    hit = np.unique(lab[seed & mask])
    hit = hit[hit > 0]
    if len(hit) == 0:
        counts = np.bincount(lab.ravel())
        counts[0] = 0
        hit = [int(np.argmax(counts))]
    return np.isin(lab, hit)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    u = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b)) / u if u else 0.0


def _grabcut(rgb: np.ndarray, gc_mask: np.ndarray, iters: int, max_px: int = 0) -> np.ndarray:
    """GrabCut (mask init) on an RGB crop; returns the foreground as bool. A crop of more than `max_px`
    pixels (when > 0) is cut at a lower resolution and the result scaled back (GrabCut's cost is linear
    in pixels; the mask's edge moves by under a pixel of the original)."""
    import cv2

    h, w = gc_mask.shape
    if max_px and h * w > max_px:
        f = math.sqrt(max_px / (h * w))
        sw, sh = max(2, int(round(w * f))), max(2, int(round(h * f)))
        small = _grabcut(cv2.resize(rgb, (sw, sh), interpolation=cv2.INTER_AREA),
                         cv2.resize(gc_mask, (sw, sh), interpolation=cv2.INTER_NEAREST), iters)
        up = cv2.resize(small.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        out = up > 0.5
        out[gc_mask == cv2.GC_BGD] = False
        return out

    if not ((gc_mask == cv2.GC_FGD) | (gc_mask == cv2.GC_PR_FGD)).any():
        return np.zeros(gc_mask.shape, bool)
    if not ((gc_mask == cv2.GC_BGD) | (gc_mask == cv2.GC_PR_BGD)).any():
        return (gc_mask == cv2.GC_FGD) | (gc_mask == cv2.GC_PR_FGD)
    bgd = np.zeros((1, 65), np.float64)
    fgd = np.zeros((1, 65), np.float64)
    m = gc_mask.copy()
    cv2.setRNGSeed(0)  # GrabCut seeds its colour models with k-means on OpenCV's global RNG: same input, same cut
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    try:
        cv2.grabCut(bgr, m, None, bgd, fgd, iters, cv2.GC_INIT_WITH_MASK)
    except cv2.error:  # degenerate colour statistics (e.g. a flat crop): keep the initial guess
        pass
    return (m == cv2.GC_FGD) | (m == cv2.GC_PR_FGD)


def _disc(mask: np.ndarray, pts, value: int, r: int, offset=(0, 0)) -> None:
    import cv2

    for x, y in pts:
        cv2.circle(mask, (int(round(x - offset[0])), int(round(y - offset[1]))), r, value, -1)


# --- the prompted tracker ------------------------------------------------------------------------------


class _Track:
    def __init__(self, cfg: TrackerConfig):
        self.cfg = cfg
        self.mask: np.ndarray | None = None  # last accepted mask (bool, H x W)
        self.gray: np.ndarray | None = None  # gray frame of the last accepted mask
        self.colour: ColourModel | None = None
        self.ref_area = 0.0
        self.template: tuple[np.ndarray, np.ndarray] | None = None  # prompt-frame gray crop and its mask
        self.skip_skin = False
        self.lost_for = 0
        self.skipped = 0  # corrupt frames since the last accepted mask
        self.last_box = None
        self._M = None  # the last flow transform (2x3)
        self.score: float | None = None  # colour score of the last accepted mask
        self.static_run = 0  # frames in a row the mask was kept without refinement
        self._moved = None  # (last frame warped by the mask's motion, this frame), gray, while following
        self._hand = self._hand_wide = None  # this frame's hand mask, and grown by the margin (or None)
        self._prev_hand = None  # the hand mask of the last frame tracked
        self._hidden = None  # the refined mask's companion: the object's part under the hand
        self._last_idx = np.zeros(0, np.int64)

    # first frame ----------------------------------------------------------------------------------
    def init(self, rgb: np.ndarray, gray: np.ndarray, prompt: PromptSpec,
             hand: np.ndarray | None = None) -> tuple[np.ndarray, float] | None:
        import cv2

        self._set_hand(hand)

        h, w = gray.shape
        pts = np.asarray(prompt.points, float).reshape(-1, 2)
        if prompt.box is not None:
            box = _clip_box(*prompt.box, w, h)
        else:
            span = np.ptp(pts, axis=0) if len(pts) > 1 else np.zeros(2)
            pad = max(30.0, float(span.max()))
            box = _clip_box(pts[:, 0].min() - pad, pts[:, 1].min() - pad, pts[:, 0].max() + pad, pts[:, 1].max() + pad, w, h)
        if box[2] - box[0] < 2 or box[3] - box[1] < 2:
            return None
        roi = _grow(box, 0.3, 10, w, h)
        x0, y0, x1, y1 = roi
        gc = np.full((y1 - y0, x1 - x0), cv2.GC_BGD, np.uint8)
        gc[box[1] - y0 : box[3] - y0, box[0] - x0 : box[2] - x0] = cv2.GC_PR_FGD
        if prompt.box is None:  # clicks only: the region around them is only probably background
            gc[gc == cv2.GC_BGD] = cv2.GC_PR_BGD
            gc[:2, :] = gc[-2:, :] = cv2.GC_BGD
            gc[:, :2] = gc[:, -2:] = cv2.GC_BGD
        _disc(gc, pts, cv2.GC_FGD, 3, (x0, y0))
        _disc(gc, prompt.negative_points, cv2.GC_BGD, 3, (x0, y0))
        crop_rgb = self._hide_hand(rgb, gc, (x0, y0, x1, y1))
        core_r = max(2, min(box[2] - box[0], box[3] - box[1]) // 6)
        bx = ((box[0] + box[2]) // 2, (box[1] + box[3]) // 2)
        fg = _grabcut(crop_rgb, gc.copy(), self.cfg.grabcut_iters_init)
        if np.count_nonzero(fg) < self.cfg.min_area_px and not len(pts):
            # GrabCut collapsed to nothing: an object coloured like its surroundings (a brown teddy on a
            # brown table) lets the background model take every pixel of a box-only prompt. A box is
            # drawn round the object, so its centre is the object's: hold that core as sure foreground
            # and cut again.
            _disc(gc, [bx], cv2.GC_FGD, core_r, (x0, y0))
            fg = _grabcut(crop_rgb, gc, self.cfg.grabcut_iters_init)
        full = np.zeros((h, w), bool)
        full[y0:y1, x0:x1] = fg
        hidden = None
        if self._hand is not None and self.cfg.hand_cut:
            hidden = self._hand & _bbox_mask(box, (h, w))  # the prompt box's part under the hand
            full &= ~self._hand
        seed = np.zeros((h, w), bool)
        if len(pts):
            _disc(seed.view(np.uint8), pts, 1, 2)
        else:
            _disc(seed.view(np.uint8), [bx], 1, core_r)
        full = _keep_components(full, seed)
        full = _close(full)
        if np.count_nonzero(full) < self.cfg.min_area_px:
            return None
        rx0, ry0, rx1, ry1 = _grow(_bbox(full), 0.6, 20, w, h)
        crop = rgb[ry0:ry1, rx0:rx1]
        idx = _hsv_index(crop)
        fg = full[ry0:ry1, rx0:rx1]
        ring = ~_dilate(fg, 3)
        if self._hand_wide is not None and self.cfg.hand_cut:  # the hand is neither the object's colours nor its surroundings'
            ring &= ~self._hand_wide[ry0:ry1, rx0:rx1]
        self.colour = ColourModel(idx, fg, ring, keep=self.cfg.bg_keep)
        self.skip_skin = self.cfg.exclude_skin and float(skin_mask(crop)[fg].mean()) < 0.05
        bx0, by0, bx1, by1 = _bbox(full)
        self.template = (gray[by0:by1, bx0:bx1].copy(), full[by0:by1, bx0:bx1].copy())
        score = float(self.colour.posterior(idx[fg]).mean())
        self.score = score
        self._accept(full if hidden is None else full | (hidden & _dilate(full, 2 * self.cfg.band_px)), gray)
        return full, score

    def _set_hand(self, hand: np.ndarray | None) -> None:
        """This frame's hand mask (None: no hand seen, or no hand input); the grown one for the models."""
        self._hand = hand if hand is not None and hand.any() else None
        self._hand_wide = _dilate(self._hand, self.cfg.hand_margin_px) if self._hand is not None else None

    def _hide_hand(self, rgb: np.ndarray, gc: np.ndarray, roi) -> np.ndarray:
        """The RGB crop for GrabCut with the hand's pixels marked background and painted one flat colour:
        GrabCut then learns nothing of the hand's colours (a skin-coloured object such as a brown box
        would otherwise lose its pixels to a background mixture that learnt the hand), and the edge
        between object and hand costs little to cut. The margin around the hand keeps its colours (it is
        mostly the object's, between and beside the fingers) and is only probably background where it
        was surely background."""
        x0, y0, x1, y1 = roi
        crop = rgb[y0:y1, x0:x1]
        if self._hand is None or not self.cfg.hand_cut:
            return crop
        import cv2

        hw = self._hand_wide[y0:y1, x0:x1]
        core = self._hand[y0:y1, x0:x1]
        out = crop.copy()
        out[core] = (255, 0, 255)
        gc[core] = cv2.GC_BGD
        gc[hw & ~core & (gc == cv2.GC_BGD)] = cv2.GC_PR_BGD
        return out

    def _accept(self, mask: np.ndarray, gray: np.ndarray) -> None:
        area = float(np.count_nonzero(mask))
        self.ref_area = area if self.ref_area == 0 else 0.9 * self.ref_area + 0.1 * area
        self.mask, self.gray = mask, gray
        self.last_box = _bbox(mask)
        self.lost_for = 0
        self.skipped = 0

    # following frames -------------------------------------------------------------------------------
    def step(self, rgb: np.ndarray, gray: np.ndarray, hand: np.ndarray | None = None) -> tuple[np.ndarray, float] | None:
        """The object's visible mask in this frame, or None when it is lost. `hand`: the tracked hand's
        pixels in this frame (see `hand_mask`). The hand is in front of the object: its pixels are cut out
        of the returned mask, while the part of the object it covers is carried along in the tracker's
        state (warped with the object), so the object is neither dropped for shrinking under the hand nor
        short of that part once the hand moves away."""
        if self.mask is None or self.colour is None:
            return None
        self._moved = None
        self._set_hand(hand)
        self._hidden = None
        cand = self._follow(rgb, gray) if self.lost_for == 0 else None
        if cand is None:  # flow failed, or the object was lost: look for it by colour near its last place
            self._hidden = None
            cand = self._search(rgb, gray)
        if cand is None:
            self.lost_for += 1
            self._prev_hand = self._hand
            return None
        mask, score = cand
        state = mask
        if self._hand is not None and self.cfg.hand_cut:
            state = mask | self._hidden if self._hidden is not None else mask
            mask = mask & ~self._hand
            if np.count_nonzero(mask) < self.cfg.min_area_px:
                self.lost_for += 1
                self._prev_hand = self._hand
                return None
        self.score = score
        self._accept(state, gray)
        self._prev_hand = self._hand
        self._learn_surroundings(rgb, mask)
        return mask, score

    def _learn_surroundings(self, rgb: np.ndarray, mask: np.ndarray) -> None:
        """Feed the colours of a ring around the accepted mask (a gap left, in case the mask is short of
        the object's edge) into the background model."""
        box = _bbox(mask)
        h, w = mask.shape
        x0, y0, x1, y1 = _grow(box, 0.0, self.cfg.bg_ring_px[1] + 2, w, h)
        m = mask[y0:y1, x0:x1]
        ring = _dilate(m, self.cfg.bg_ring_px[1]) & ~_dilate(m, self.cfg.bg_ring_px[0])
        if self._hand_wide is not None and self.cfg.hand_cut:
            ring &= ~self._hand_wide[y0:y1, x0:x1]
        self.colour.update_background(_hsv_index(rgb[y0:y1, x0:x1])[ring], self.cfg.bg_rate)

    def _warp(self, gray: np.ndarray) -> np.ndarray | None:
        import cv2

        prev, mask = self.gray, self.mask
        h, w = gray.shape
        self._M = None
        bx0, by0, bx1, by1 = _grow(_bbox(mask), 0.0, 8, w, h)
        where = _dilate(mask[by0:by1, bx0:bx1], 2)
        if self._prev_hand is not None and self.cfg.hand_flow:  # corners on the hand follow the hand, not the object
            where = where & ~_dilate(self._prev_hand[by0:by1, bx0:bx1], self.cfg.hand_margin_px)
        feats = cv2.goodFeaturesToTrack(prev[by0:by1, bx0:bx1], maxCorners=120, qualityLevel=0.01, minDistance=3,
                                        mask=where.astype(np.uint8) * 255, blockSize=5)
        if feats is not None:
            feats = (feats + np.array([bx0, by0], np.float32)).astype(np.float32)
        M = None
        if feats is not None and len(feats) >= 4:
            lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
            # flow inside a window around the object (its size again, and at least 48 px, each way)
            mx, my = max(48, bx1 - bx0), max(48, by1 - by0)
            wx0, wy0, wx1, wy1 = _clip_box(bx0 - mx, by0 - my, bx1 + mx, by1 + my, w, h)
            off = np.array([wx0, wy0], np.float32)
            pw, cw = prev[wy0:wy1, wx0:wx1], gray[wy0:wy1, wx0:wx1]
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(pw, cw, feats - off, None, **lk)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(cw, pw, nxt, None, **lk)
            nxt, back = nxt + off, back + off
            fb = np.linalg.norm((back - feats).reshape(-1, 2), axis=1)
            ok = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < 1.0)
            if ok.sum() >= 4:
                M, inl = cv2.estimateAffinePartial2D(feats[ok], nxt[ok], method=cv2.RANSAC, ransacReprojThreshold=2.0)
                if M is not None and inl is not None and inl.sum() < 4:
                    M = None
            if M is None and ok.sum() >= 2:
                d = np.median((nxt - feats).reshape(-1, 2)[ok], axis=0)
                M = np.array([[1, 0, d[0]], [0, 1, d[1]]], np.float64)
        if M is None:
            return None
        self._M = M
        warped = cv2.warpAffine(mask.astype(np.uint8), M, (w, h), flags=cv2.INTER_NEAREST)
        self._moved = (cv2.warpAffine(prev, M, (w, h), flags=cv2.INTER_LINEAR), gray)
        return warped.astype(bool)

    def _refine(self, rgb: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, float] | None:
        import cv2

        h, w = guess.shape
        box = _bbox(guess)
        if box is None:
            return None
        x0, y0, x1, y1 = _grow(box, 0.25, self.cfg.band_px + 4, w, h)
        g = guess[y0:y1, x0:x1]
        idx = _hsv_index(rgb[y0:y1, x0:x1])
        post = self.colour.posterior(idx)
        band = _dilate(g, self.cfg.band_px)
        gc = np.full(g.shape, cv2.GC_BGD, np.uint8)
        gc[band] = cv2.GC_PR_BGD
        gc[g] = cv2.GC_PR_FGD
        gc[band & ~g & (post > 0.85)] = cv2.GC_PR_FGD
        gc[g & (post < 0.15)] = cv2.GC_PR_BGD
        skin = skin_mask(rgb[y0:y1, x0:x1]) if self.skip_skin else None
        if skin is not None:
            gc[skin] = cv2.GC_BGD
        crop_rgb = self._hide_hand(rgb, gc, (x0, y0, x1, y1))
        fg = _grabcut(crop_rgb, gc, self.cfg.grabcut_iters_track, self.cfg.grabcut_max_px)
        fg = gate_by_colour(fg, post, self.cfg.colour_gate, self.cfg.gate_edge_px)
        # GrabCut's 5-component GMMs can drop at once a face that shares the table's colours (a box's shaded
        # side), which then never comes back: when a large part of the warped mask that the object's colour
        # model favours is dropped, it stays
        hand = self._hand[y0:y1, x0:x1] if self._hand is not None and self.cfg.hand_cut else None
        seen = g if hand is None else g & ~hand  # the warped mask's part not under the hand
        dropped = seen & (post > self.cfg.keep_colour) & ~fg
        nd, ng = np.count_nonzero(dropped), np.count_nonzero(seen)
        if self._moved is not None and self.cfg.max_drop[0] * ng < nd <= self.cfg.max_drop[1] * ng:
            # ... unless something came over them (the hand): those pixels changed since the last frame
            before, now = self._moved
            same = np.abs(before[y0:y1, x0:x1].astype(np.int16) - now[y0:y1, x0:x1]) <= self.cfg.same_gray
            fg |= dropped & same
        if skin is not None:
            fg &= ~skin
        if hand is not None:
            fg &= ~hand
        fg = _keep_components(fg, _erode(seen, 2) if seen.any() else _erode(g, 2))
        fg = _close(fg)
        if hand is not None:
            fg &= ~hand
        full = np.zeros((h, w), bool)
        full[y0:y1, x0:x1] = fg
        area = np.count_nonzero(full)
        if area < self.cfg.min_area_px:
            return None
        score = float(post[fg].mean())
        self._last_idx = idx[fg]
        lo, hi = self.cfg.area_ratio
        hidden = None
        if hand is not None:
            # the guess's part under the hand is the object's too (the hand is in front of it), if it joins
            # the visible part: it counts towards the area and is carried in the tracker's state
            hc = g & hand & _dilate(fg, 2 * self.cfg.band_px)
            hidden = np.zeros((h, w), bool)
            hidden[y0:y1, x0:x1] = hc
        amodal = area + (np.count_nonzero(hidden) if hidden is not None else 0)
        if score < self.cfg.min_colour_score or not (lo <= amodal / max(self.ref_area, 1.0) <= hi):
            return None
        if _iou(full, guess if hand is None else guess & ~self._hand) < self.cfg.min_overlap:
            return None
        self._hidden = hidden
        return full, score

    def _follow(self, rgb, gray):
        self._moved = None
        prev = self.gray
        warped = self._warp(gray)
        if warped is None or not warped.any():
            return None
        if self._static(prev, gray):  # nothing moved in or around the object: its mask stands (no GrabCut)
            self.static_run += 1
            return self.mask, self.score
        self.static_run = 0
        return self._refine(rgb, warped)

    def _static(self, prev: np.ndarray, gray: np.ndarray) -> bool:
        """The flow says the object stayed put (under half a pixel) and hardly a pixel around it changed
        its grey level; at most `static_max` frames in a row (lighting may drift slowly)."""
        M = self._M
        if self.static_run >= self.cfg.static_max or M is None or self.score is None:
            return False
        if np.abs(M[:, :2] - np.eye(2)).max() > 0.005 or np.abs(M[:, 2]).max() > 0.5:
            return False
        h, w = gray.shape
        x0, y0, x1, y1 = _grow(self.last_box, 0.25, self.cfg.band_px + 4, w, h)
        diff = np.abs(prev[y0:y1, x0:x1].astype(np.int16) - gray[y0:y1, x0:x1]) > self.cfg.same_gray
        return np.count_nonzero(diff) <= self.cfg.static_change * diff.size

    def _search(self, rgb, gray):
        """Find a lost object again near its last place: first as a blob of its colours, then (textured
        objects whose colours the hand or table share) by matching its prompt-frame appearance."""
        h, w = gray.shape
        grow = min(self.cfg.search_growth ** (self.lost_for + self.skipped + 1), max(w, h))
        win = _grow(self.last_box, 0.5 * grow, 8, w, h)
        blob = self._colour_blob(rgb, win)
        for guess in (blob, self._template_match(gray, win)):
            if guess is None:
                continue
            out = self._refine(rgb, guess)
            if out is not None and self.colour.similarity(self._last_idx) >= self.cfg.min_similarity:
                return out
        if blob is not None and self.cfg.accept_blob:
            # GrabCut can lose the object to a similar-coloured neighbour in its band (a green bottle held
            # over a green bowl): the blob of the object's colours stands, if its colours match the object's
            blob = _close(blob)
            idx = _hsv_index(rgb)[blob]
            if self.colour.similarity(idx) >= self.cfg.min_similarity:
                return blob, float(self.colour.posterior(idx).mean())
        return None

    def _colour_blob(self, rgb, win) -> np.ndarray | None:
        """The blob of the object's colours nearest its last place, with a plausible area, among the
        `blob_candidates` nearest those whose colour histogram matches the object's (`min_similarity`),
        else the nearest: a lost object is often carried away by the hand, and the nearest blob is then
        a patch of table or shadow sharing a few of its colours. A blob merged with a similar-coloured
        neighbour (a green bottle over a green bowl) is too large at the first threshold; stricter ones
        split it."""
        import cv2

        x0, y0, x1, y1 = win
        h, w = rgb.shape[:2]
        bx = self.last_box
        idx = _hsv_index(rgb[y0:y1, x0:x1])
        post = self.colour.posterior(idx)
        skin = skin_mask(rgb[y0:y1, x0:x1]) if self.skip_skin else None
        lo, hi = self.cfg.area_ratio
        last_c = np.array([(bx[0] + bx[2]) / 2 - x0, (bx[1] + bx[3]) / 2 - y0])
        for thr in self.cfg.search_colour:
            cand = post > thr
            if skin is not None:
                cand &= ~skin
            if self._hand_wide is not None and self.cfg.hand_cut:
                cand &= ~self._hand_wide[y0:y1, x0:x1]
            cand = cv2.morphologyEx(cand.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
            n, lab, stats, cents = cv2.connectedComponentsWithStats(cand, connectivity=8)
            fit = [i for i in range(1, n) if lo <= stats[i, cv2.CC_STAT_AREA] / max(self.ref_area, 1.0) <= hi]
            fit.sort(key=lambda i: float(np.linalg.norm(cents[i] - last_c)))
            best = fit[0] if fit else None
            if len(fit) > 1:
                like = [i for i in fit[: self.cfg.blob_candidates]
                        if self.colour.similarity(idx[lab == i]) >= self.cfg.min_similarity]
                best = like[0] if like else best
            if best is not None:
                guess = np.zeros((h, w), bool)
                guess[y0:y1, x0:x1] = lab == best
                return guess
        return None

    def _template_match(self, gray, win) -> np.ndarray | None:
        """The prompt-frame mask placed where the prompt-frame appearance correlates best with the
        window (three scales around the current size); None below `min_template_score`."""
        import cv2

        if self.template is None:
            return None
        tmpl, tmask = self.template
        x0, y0, x1, y1 = win
        region = gray[y0:y1, x0:x1]
        base = math.sqrt(max(self.ref_area, 1.0) / max(np.count_nonzero(tmask), 1))
        best = (-1.0, None)
        for f in (0.85 * base, base, 1.15 * base):
            th, tw = int(round(tmpl.shape[0] * f)), int(round(tmpl.shape[1] * f))
            if th < 8 or tw < 8 or th > region.shape[0] or tw > region.shape[1]:
                continue
            t = cv2.resize(tmpl, (tw, th), interpolation=cv2.INTER_AREA)
            res = cv2.matchTemplate(region, t, cv2.TM_CCOEFF_NORMED)
            _, score, _, loc = cv2.minMaxLoc(res)
            if score > best[0]:
                m = cv2.resize(tmask.astype(np.uint8), (tw, th), interpolation=cv2.INTER_NEAREST).astype(bool)
                best = (score, (loc, m))
        if best[1] is None or best[0] < self.cfg.min_template_score:
            return None
        (lx, ly), m = best[1]
        guess = np.zeros(gray.shape, bool)
        guess[y0 + ly : y0 + ly + m.shape[0], x0 + lx : x0 + lx + m.shape[1]] = m
        return guess


def gate_by_colour(fg: np.ndarray, post: np.ndarray, thr: float, edge_px: int) -> np.ndarray:
    """GrabCut's foreground `fg` without the pixels whose P(object | colour) `post` is at or below `thr`
    (GrabCut's own colour mixtures can keep background that the object's colour model rules out), except
    those within `edge_px` of a pixel that passes: the object's edge pixels mix its colour with the
    background's and fail the colour test although they are the object's (a gate without that allowance
    cut the masks' outer pixel: mask IoU 0.845 against 0.856 with it, and 0.852 without any gate, on 20
    synthesized demos). A background region GrabCut kept loses all but that rim."""
    kept = fg & (post > thr)
    if edge_px > 0:
        kept |= fg & _dilate(kept, edge_px)
    return kept


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    import cv2

    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.dilate(mask.astype(np.uint8), k).astype(bool)


def _erode(mask: np.ndarray, r: int) -> np.ndarray:
    import cv2

    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    out = cv2.erode(mask.astype(np.uint8), k).astype(bool)
    return out if out.any() else mask.astype(bool)


def _close(mask: np.ndarray) -> np.ndarray:
    import cv2

    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)


def segment_prompted(
    frames: Iterable[tuple[int, np.ndarray | None]],
    n_frames: int,
    size: tuple[int, int],
    prompts: Sequence[PromptSpec],
    bad_frames: Iterable[int] = (),
    fill_gaps: int = 0,
    config: TrackerConfig = TrackerConfig(),
    progress: Progress | None = None,
    hands: Callable[[int], np.ndarray | None] | None = None,
) -> SegmentResult:
    """Track each prompted object through `frames` ((index, RGB HxWx3 uint8) in increasing order; an index
    missing from the stream, listed in `bad_frames`, or given as None is a corrupt frame). `hands`, when
    given, returns frame t's hand pixels (bool HxW, e.g. `hand_mask` of the hand tracker's joints) or None
    where no hand was tracked: they are cut out of the objects' masks and kept out of their colour models."""
    import cv2

    w, h = size
    K = len(prompts)
    masks = np.zeros((n_frames, K, h, w), np.uint8)
    valid = np.zeros((n_frames, K), bool)
    score = np.zeros((n_frames, K), np.float32)
    bad = set(int(b) for b in bad_frames)
    tracks = [_Track(config) for _ in prompts]
    started = [False] * K
    seen = set()
    last_t = -1
    for t, rgb in frames:
        if t < 0 or t >= n_frames or t <= last_t:
            raise StageError(f"frame index {t} outside 0..{n_frames - 1} or out of order (after {last_t})")
        for tr in tracks:
            tr.skipped += t - last_t - 1  # frames the decoder never delivered
        last_t = t
        seen.add(t)
        if rgb is None or t in bad:
            for tr in tracks:
                tr.skipped += 1
            continue
        if rgb.shape[:2] != (h, w):
            raise StageError(f"frame {t} is {rgb.shape[1]}x{rgb.shape[0]}, expected {w}x{h}")
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        hand = hands(t) if hands is not None else None
        if hand is not None and hand.shape != (h, w):
            raise StageError(f"frame {t}: the hand mask is {hand.shape[1]}x{hand.shape[0]}, expected {w}x{h}")
        for k, (tr, pr) in enumerate(zip(tracks, prompts)):
            if not started[k]:
                if t < pr.frame:
                    continue
                started[k] = True  # the prompt frame, or the first good frame after it if that was corrupt
                out = tr.init(rgb, gray, pr, hand) if t == pr.frame else None
            else:
                out = tr.step(rgb, gray, hand)
            if out is not None:
                masks[t, k] = out[0]
                valid[t, k] = True
                score[t, k] = out[1]
        if progress is not None:
            progress((t + 1) / n_frames, f"segment frame {t + 1}/{n_frames}")
    interpolated = np.zeros_like(valid)
    if fill_gaps > 0:
        corrupt = bad | (set(range(n_frames)) - seen)
        fill_lost(masks, valid, interpolated, fill_gaps, corrupt)
    return SegmentResult(masks, valid, interpolated, score, [p.name for p in prompts])


def fill_lost(masks: np.ndarray, valid: np.ndarray, interpolated: np.ndarray, max_gap: int, corrupt=()) -> None:
    """In place: a run of at most `max_gap` invalid (not corrupt) frames between two valid ones gets the
    earlier mask shifted along the line between the two masks' centroids; marked valid and interpolated."""
    import cv2

    T, K, h, w = masks.shape
    corrupt = set(corrupt)
    for k in range(K):
        t = 0
        while t < T:
            if valid[t, k]:
                t += 1
                continue
            start = t
            while t < T and not valid[t, k]:
                t += 1
            end = t  # first valid after the run, or T
            gap = range(start, end)
            if start == 0 or end == T or len(gap) > max_gap or any(g in corrupt for g in gap):
                continue
            a, b = masks[start - 1, k].astype(bool), masks[end, k].astype(bool)
            ca = np.argwhere(a).mean(axis=0)[::-1]
            cb = np.argwhere(b).mean(axis=0)[::-1]
            for g in gap:
                f = (g - start + 1) / (end - start + 1)
                d = (cb - ca) * f
                M = np.array([[1, 0, d[0]], [0, 1, d[1]]], np.float64)
                masks[g, k] = cv2.warpAffine(masks[start - 1, k], M, (w, h), flags=cv2.INTER_NEAREST)
                valid[g, k] = True
                interpolated[g, k] = True


# --- SAM3 video ---------------------------------------------------------------------------------------


class Sam3VideoSegmenter:
    """transformers' Sam3VideoModel from a local folder; one text query per object name.

    The frames are prepared as Sam3VideoProcessor prepares them (resized to the model's square input,
    scaled to [0, 1], normalised with the folder's preprocessor mean/std, default 0.5/0.5) and the names
    tokenised with the folder's tokenizer (padded to 32), straight into a Sam3VideoInferenceSession: the
    processor class itself needs torchvision, which this environment's CPU torch cannot have beside it."""

    def __init__(self, weights: str | Path, device: str | None = None):
        from transformers import AutoTokenizer

        from dppipe.vision.backends import load_pretrained

        self.weights = Path(weights)
        self.model, _, self.device = load_pretrained("sam3", weights, model_class="Sam3VideoModel",
                                                     processor_class=None, device=device)
        self.folder = Path(self.model.name_or_path or self.weights)
        self.tokenizer = AutoTokenizer.from_pretrained(self.folder, local_files_only=True)
        size = int(self.model.config.detector_config.vision_config.backbone_config.image_size)
        mean, std = [0.5] * 3, [0.5] * 3
        for name in ("video_preprocessor_config.json", "preprocessor_config.json"):
            f = self.folder / name
            if f.is_file():
                import json

                pc = json.loads(f.read_text())
                sz = pc.get("size") or {}
                size = int(sz.get("height", size)) if isinstance(sz, dict) else int(sz)
                mean, std = pc.get("image_mean", mean), pc.get("image_std", std)
                break
        self.size = size
        self.mean = np.asarray(mean, np.float32)
        self.std = np.asarray(std, np.float32)

    def _pixels(self, frames: Sequence[np.ndarray]):
        import cv2
        import torch

        out = np.empty((len(frames), 3, self.size, self.size), np.float32)
        for i, f in enumerate(frames):
            x = cv2.resize(f, (self.size, self.size), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
            out[i] = ((x - self.mean) / self.std).transpose(2, 0, 1)
        return torch.from_numpy(out)

    def segment(
        self,
        frames: Sequence[np.ndarray | None],
        names: Sequence[str],
        progress: Progress | None = None,
    ) -> SegmentResult:
        """`frames`: every frame in order, None for a corrupt one (the previous good frame stands in as the
        model's input there, and its output is discarded: those frames are invalid)."""
        import torch
        from transformers.models.sam3_video.modeling_sam3_video import Sam3VideoInferenceSession

        T = len(frames)
        first = next((f for f in frames if f is not None), None)
        if first is None:
            raise StageError("sam3: every frame of the episode is corrupt")
        h, w = first.shape[:2]
        filled, last = [], first
        for f in frames:
            last = f if f is not None else last
            filled.append(last)
        dtype = self.model.dtype
        session = Sam3VideoInferenceSession(
            video=self._pixels(filled).to(dtype), video_height=h, video_width=w,  # frames stay in host memory
            inference_device=self.device, video_storage_device="cpu", inference_state_device=self.device,
            dtype=dtype,
        )
        for name in names:
            pid = session.add_prompt(name)
            if pid not in session.prompt_input_ids:
                enc = self.tokenizer(name, return_tensors="pt", padding="max_length", max_length=32, truncation=True)
                session.prompt_input_ids[pid] = enc["input_ids"].to(self.device)
                session.prompt_attention_masks[pid] = enc["attention_mask"].to(self.device)
        K = len(names)
        masks = np.zeros((T, K, h, w), np.uint8)
        valid = np.zeros((T, K), bool)
        score = np.zeros((T, K), np.float32)
        chosen: dict[str, int] = {}
        with torch.inference_mode():
            for n, out in enumerate(self.model.propagate_in_video_iterator(inference_session=session)):
                t = int(out.frame_idx)
                per_name = self._objects(session, out, h, w)
                for k, name in enumerate(names):
                    objs = per_name.get(name, {})
                    if name not in chosen and objs:
                        chosen[name] = max(objs, key=lambda i: objs[i][1])
                    oid = chosen.get(name)
                    if oid is None or oid not in objs or frames[t] is None:
                        continue
                    m, sc = objs[oid]
                    masks[t, k] = m
                    valid[t, k] = True
                    score[t, k] = sc
                if progress is not None:
                    progress((n + 1) / T, f"sam3 frame {n + 1}/{T}")
        return SegmentResult(masks, valid, np.zeros_like(valid), score, list(names))

    @staticmethod
    def _objects(session, out, h: int, w: int) -> dict[str, dict[int, tuple[np.ndarray, float]]]:
        """prompt text -> {object id: (mask at video size, score)} for one frame's output, without objects
        the model suppressed or removed during its hot start, and without empty masks."""
        import torch

        hide = set(out.suppressed_obj_ids or []) | set(getattr(session, "hotstart_removed_obj_ids", set()))
        result: dict[str, dict[int, tuple[np.ndarray, float]]] = {}
        for oid, low in out.obj_id_to_mask.items():
            if oid in hide:
                continue
            up = torch.nn.functional.interpolate(low.unsqueeze(1).float(), size=(h, w), mode="bilinear",
                                                 align_corners=False)[0, 0]
            m = (up > 0).cpu().numpy()
            if not m.any():
                continue
            text = session.prompts[session.obj_id_to_prompt_id[int(oid)]]
            result.setdefault(text, {})[int(oid)] = (m.astype(np.uint8), float(out.obj_id_to_score[oid]))
        return result


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """IoU of two boolean masks (1.0 when both are empty)."""
    pred, gt = pred.astype(bool), gt.astype(bool)
    u = np.count_nonzero(pred | gt)
    return float(np.count_nonzero(pred & gt)) / u if u else 1.0
