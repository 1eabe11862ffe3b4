"""Public labelled hand images (2D keypoints) for the hand-track bench, and the 2D score.

`load(folder)` reads the folders it finds under `folder` (searched recursively by name: `panoptic`,
`onehand10k`, `freihand`, `rhd`, `interhand2.6m`, `coco`), each holding a few images with COCO-style JSON
annotations, as the test data of pose-estimation toolkits ships them. Every labelled hand becomes one
`LabelledHand`: its image, the 21 keypoints in MediaPipe / OpenPose order (wrist; thumb CMC, MCP, IP, tip;
then index, middle, ring and pinky from knuckle to tip), which of them are labelled, and the camera
intrinsics where the data gives them (rhd, interhand2.6m).

Per data set:
- panoptic, onehand10k, freihand: `annotations[].keypoints`, 21 x (x, y, v) flattened, already in that
  order; v > 0 labelled.
- rhd: `keypoints` 21 x [x, y, v] in the data set's own order, each digit listed from tip to knuckle, so
  each digit's four are reversed; intrinsics in `images[].cam_param` (focal, princpt).
- interhand2.6m: no 2D keypoints; the 3D joints (mm, world frame) of `*_joint_3d.json`, 42 per frame
  (right hand then left, each digit from tip to knuckle, the wrist last), are projected with the capture's
  camera of `*_camera.json` (campos, camrot, focal, princpt); `joint_valid` marks the labelled ones, a hand
  with fewer than 10 is left out.
- coco (COCO-WholeBody): `lefthand_kpts` / `righthand_kpts` of each person where `lefthand_valid` /
  `righthand_valid`, keypoints with a score above 0 labelled.

`prepare(hand)` gives the image the bench runs on: the whole image when the hand is large in it (its
keypoints' box at least a quarter of the image's shorter side), else a square crop around the hand,
twice the box's longer side (clipped to the image), the way a user would film or cut a close-up.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

DATASETS = ("panoptic", "onehand10k", "freihand", "rhd", "interhand2.6m", "coco")
MIN_LABELLED = 10  # a hand with fewer labelled keypoints is not scored
SMALL_HAND = 0.25  # the hand's box under this share of the image's shorter side: the image is cropped
CROP_MARGIN = 2.0  # the crop's side over the hand box's longer side

# each digit from tip to knuckle -> knuckle to tip: the 21-joint order of rhd's list
_RHD_ORDER = [0] + [b + k for b in (1, 5, 9, 13, 17) for k in (3, 2, 1, 0)]
# interhand2.6m, per hand: digits tip first (thumb 0-3, index 4-7, ..., pinky 16-19), the wrist 20
_IH_ORDER = [20] + [b + k for b in (0, 4, 8, 12, 16) for k in (3, 2, 1, 0)]


@dataclasses.dataclass
class LabelledHand:
    dataset: str
    image: Path
    uv: np.ndarray  # (21, 2) pixels of the whole image, MediaPipe order
    visible: np.ndarray  # (21,) labelled
    K: np.ndarray | None = None  # (3, 3) the data's intrinsics of the whole image, or None
    side: str | None = None  # 'left' / 'right' where the data says

    @property
    def name(self) -> str:
        return f"{self.dataset}/{self.image.name}" + (f":{self.side}" if self.side else "")


@dataclasses.dataclass
class Prepared:
    rgb: np.ndarray  # (H, W, 3) uint8, the image the bench runs on
    uv: np.ndarray  # (21, 2) the labels in its pixels
    visible: np.ndarray  # (21,)
    K_data: np.ndarray | None  # the data's intrinsics moved into it, or None
    K_guess: np.ndarray  # fx = fy = 0.9 x its width, the principal point at its centre
    cropped: bool
    diag: float  # the labelled keypoints' box diagonal, pixels: what the 2D errors are divided by
    offset: np.ndarray  # (2,) where its pixel (0, 0) lies in the whole image


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"{path}: cannot read the annotations: {exc}") from None


def _coco_style(folder: Path, name: str) -> list[LabelledHand]:
    out = []
    for js in sorted(folder.glob("*.json")):
        doc = _read_json(js)
        if not isinstance(doc, dict) or "annotations" not in doc or "images" not in doc:
            continue
        images = {im["id"]: im for im in doc["images"]}
        for a in doc["annotations"]:
            im = images.get(a.get("image_id"))
            if im is None or "keypoints" not in a:
                continue
            kp = np.asarray(a["keypoints"], dtype=np.float64).reshape(-1, 3)
            if len(kp) != 21:
                continue
            K = None
            if name == "rhd":
                kp = kp[_RHD_ORDER]
                cam = im.get("cam_param") or {}
                if "focal" in cam and "princpt" in cam:
                    (fx, fy), (cx, cy) = cam["focal"], cam["princpt"]
                    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
            side = a.get("hand_type") if a.get("hand_type") in ("left", "right") else None
            out.append(LabelledHand(name, folder / im["file_name"], kp[:, :2], kp[:, 2] > 0, K, side))
    return out


def _interhand(folder: Path) -> list[LabelledHand]:
    data = next(iter(sorted(folder.glob("*_data.json"))), None)
    cams = next(iter(sorted(folder.glob("*_camera.json"))), None)
    joints = next(iter(sorted(folder.glob("*_joint_3d.json"))), None)
    if data is None or cams is None or joints is None:
        return []
    doc, cam, j3d = _read_json(data), _read_json(cams), _read_json(joints)
    out = []
    for im in doc["images"]:
        cap, c, frame = str(im["capture"]), str(im["camera"]), str(im["frame_idx"])
        try:
            pos = np.asarray(cam[cap]["campos"][c], np.float64)
            R = np.asarray(cam[cap]["camrot"][c], np.float64)
            (fx, fy), (cx, cy) = cam[cap]["focal"][c], cam[cap]["princpt"][c]
            rec = j3d[cap][frame]
        except KeyError:
            continue
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        X = np.asarray(rec["world_coord"], np.float64)  # (42, 3) mm
        ok = np.asarray(rec["joint_valid"], bool).reshape(-1)
        Xc = (X - pos) @ R.T
        uv = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
        for h, side in enumerate(("right", "left")):
            sel = [h * 21 + k for k in _IH_ORDER]
            vis = ok[sel] & (Xc[sel, 2] > 0)
            if vis.sum() >= MIN_LABELLED:
                out.append(LabelledHand("interhand2.6m", folder / im["file_name"], uv[sel], vis, K, side))
    return out


def _coco_wholebody(folder: Path) -> list[LabelledHand]:
    out = []
    for js in sorted(folder.glob("*.json")):
        doc = _read_json(js)
        if not isinstance(doc, dict) or "annotations" not in doc:
            continue
        images = {im["id"]: im for im in doc.get("images", [])}
        for a in doc["annotations"]:
            im = images.get(a.get("image_id"))
            for side in ("left", "right"):
                if im is None or not a.get(f"{side}hand_valid") or f"{side}hand_kpts" not in a:
                    continue
                kp = np.asarray(a[f"{side}hand_kpts"], np.float64).reshape(21, 3)
                out.append(LabelledHand("coco", folder / im["file_name"], kp[:, :2], kp[:, 2] > 0, None, side))
    return out


def load(root: Path) -> list[LabelledHand]:
    """Every labelled hand (at least `MIN_LABELLED` keypoints, image present) in the data set folders under
    `root`; each folder is found by its name anywhere below it."""
    root = Path(root)
    if not root.is_dir():
        raise SystemExit(f"--labelled {root}: no such folder")
    hands: list[LabelledHand] = []
    for name in DATASETS:
        for folder in sorted(p for p in root.rglob(name) if p.is_dir()):
            if name == "interhand2.6m":
                found = _interhand(folder)
            elif name == "coco":
                found = _coco_wholebody(folder)
            else:
                found = _coco_style(folder, name)
            hands += [h for h in found if h.visible.sum() >= MIN_LABELLED and h.image.is_file()]
    return hands


def guessed_K(w: int, h: int, widths: float = 0.9) -> np.ndarray:
    """Intrinsics for an image without calibration: fx = fy = `widths` x its width, the principal point at
    its centre (0.9 widths is what the bench assumes for the uncalibrated real clips)."""
    return np.array([[widths * w, 0, w / 2], [0, widths * w, h / 2], [0, 0, 1.0]])


def prepare(hand: LabelledHand) -> Prepared:
    import cv2

    bgr = cv2.imread(str(hand.image), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"{hand.image}: cannot decode the image")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    H, W = rgb.shape[:2]
    pts = hand.uv[hand.visible]
    lo, hi = pts.min(0), pts.max(0)
    side = float((hi - lo).max())
    x0 = y0 = 0
    cropped = side < SMALL_HAND * min(H, W)
    if cropped:
        s = int(round(min(CROP_MARGIN * side, W, H)))
        c = (lo + hi) / 2
        x0 = int(np.clip(round(c[0] - s / 2), 0, W - s))
        y0 = int(np.clip(round(c[1] - s / 2), 0, H - s))
        rgb = np.ascontiguousarray(rgb[y0 : y0 + s, x0 : x0 + s])
    h, w = rgb.shape[:2]
    K_data = None
    if hand.K is not None:
        K_data = hand.K.copy()
        K_data[0, 2] -= x0
        K_data[1, 2] -= y0
    K_guess = guessed_K(w, h)
    uv = hand.uv - np.array([x0, y0], np.float64)
    return Prepared(rgb, uv, hand.visible.copy(), K_data, K_guess, cropped, float(np.linalg.norm(hi - lo)),
                    np.array([x0, y0], np.float64))


def label_diag(hand: LabelledHand) -> float:
    pts = hand.uv[hand.visible]
    return float(np.linalg.norm(pts.max(0) - pts.min(0)))


def is_this_hand(uv: np.ndarray, hand: LabelledHand, same_image: list[LabelledHand], max_error: float = 0.5) -> bool:
    """Whether a detection's landmarks `uv` (21, 2, whole-image pixels) are `hand`: their 2D error against its
    labels under `max_error` and lower than against any other labelled hand of the same image (two
    interacting hands, a crowd), so that a detection of another hand scores neither the raw nor the fit."""
    own = error_2d(uv, hand.uv, hand.visible, label_diag(hand))
    if not own < max_error:
        return False
    return all(own <= error_2d(uv, o.uv, o.visible, label_diag(o)) for o in same_image if o is not hand)


def error_2d(uv: np.ndarray, labels: np.ndarray, visible: np.ndarray, diag: float) -> float:
    """The median pixel distance between `uv` (21, 2) and the labels (21, 2) over the labelled keypoints
    (`visible` (21,)), divided by `diag` (the hand's size in pixels, e.g. its labels' box diagonal) so that
    images of any size pool; NaN where nothing is there to compare."""
    uv, labels = np.asarray(uv, np.float64), np.asarray(labels, np.float64)
    d = np.linalg.norm(uv - labels, axis=-1)[np.asarray(visible, bool)]
    d = d[np.isfinite(d)]
    return float(np.median(d) / diag) if d.size and diag > 0 else float("nan")
