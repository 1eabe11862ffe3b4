"""The simulated human hand: MANO topology, a mocap wrist, position-controlled fingers, one smooth skin.

The model is `dppipe/robot/assets/human_hand.xml` (made by `make_human_hand.py`). Its 21 keypoints,
in the MediaPipe/OpenPose order, are the origins of its segment bodies plus the five tip sites:

    0 wrist; 1-4 thumb CMC, MCP, IP, tip; 5-8 index MCP, PIP, DIP, tip; ... 17-20 pinky.

That is the definition users of MediaPipe/OpenPose/MANO keypoints expect: the wrist is the wrist joint
centre at the base of the palm, and a tip is the end of the finger on the skin (as MANO's fingertip
vertices 744/320/443/554/671), not a point inside the fingertip.

The hand frame (body `hh_palm`): z from the wrist towards the middle finger, x out of the palm, y towards
the thumb, the same convention as the robot hand's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ASSET = Path(__file__).resolve().parents[1] / "robot" / "assets" / "human_hand.xml"
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
JOINT_BODIES = ["hh_palm"] + [f"hh_{f}{i}" for f in FINGERS for i in (1, 2, 3)]  # + tip sites
TIP_SITES = [f"hh_{f}_tip" for f in FINGERS]
PARENTS = [-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19]
"""Parent of each of the 21 keypoints (bone i = keypoint i+1 -> its parent): 20 bones."""


class HumanHand:
    """The human hand as a scene part: its MJCF, and helpers to read its 21 keypoints."""

    def __init__(self, path: Path = ASSET):
        self.path = Path(path)
        self._xml: str | None = None

    def xml(self) -> str:
        if self._xml is None:
            self._xml = self.path.read_text()
        return self._xml

    @staticmethod
    def bind(model):
        """Index arrays for fast keypoint reads on a compiled model."""
        bodies = [model.body(b).id for b in JOINT_BODIES]
        sites = [model.site(s).id for s in TIP_SITES]
        return bodies, sites

    @staticmethod
    def keypoints21(model, data, bound) -> np.ndarray:
        """(21, 3) MuJoCo-world keypoints in MediaPipe order."""
        bodies, sites = bound
        out = np.empty((21, 3))
        out[0] = data.xpos[bodies[0]]
        for f in range(5):
            base = 1 + 4 * f
            for i in range(3):
                out[base + i] = data.xpos[bodies[1 + 3 * f + i]]
            out[base + 3] = data.site_xpos[sites[f]]
        return out


def bone_lengths(joints21: np.ndarray) -> np.ndarray:
    """(20,) lengths of the 20 bones of a (21, 3) keypoint set."""
    j = np.asarray(joints21)
    return np.array([np.linalg.norm(j[i] - j[PARENTS[i]]) for i in range(1, 21)], dtype=np.float32)


# -- postures (joint name without the 'hh_' prefix -> angle) ------------------------------------------

OPEN = {"thumb_cmc_abd": 0.2, "thumb_cmc": -0.1, "thumb_mcp": 0.1, "thumb_ip": 0.1,
        **{f"{f}_{j}": 0.1 for f in FINGERS[1:] for j in ("mcp", "pip", "dip")}}


def preshape(category: str, rng: np.random.Generator) -> dict[str, float]:
    """Open-hand pre-shape with the thumb opposed under the palm, per category, with a little variation."""
    j = lambda: float(rng.uniform(-0.05, 0.05))  # noqa: E731
    abd = {"ball": 0.75, "bottle": 0.7, "box": 0.7, "towel": 0.75, "teddy": 0.7}.get(category, 0.7)
    out = {"thumb_cmc_abd": abd + j(), "thumb_cmc": 0.25 + j(), "thumb_mcp": 0.1 + j(), "thumb_ip": 0.1 + j()}
    for f in FINGERS[1:]:
        out.update({f"{f}_mcp": 0.15 + j(), f"{f}_pip": 0.15 + j(), f"{f}_dip": 0.1 + j()})
    out.update({"index_abd": 0.0, "middle_abd": 0.0, "ring_abd": 0.0, "pinky_abd": 0.0})
    return out


def closed(category: str, rng: np.random.Generator) -> dict[str, float]:
    """Closing targets beyond contact (the force-limited servos stop at the object)."""
    j = lambda: float(rng.uniform(-0.05, 0.05))  # noqa: E731
    out = {"thumb_cmc_abd": 0.85 + j(), "thumb_cmc": 0.9 + j(), "thumb_mcp": 0.6 + j(), "thumb_ip": 0.6 + j()}
    for f in FINGERS[1:]:
        out.update({f"{f}_mcp": 1.2 + j(), f"{f}_pip": 1.3 + j(), f"{f}_dip": 0.9 + j()})
    out.update({"index_abd": 0.0, "middle_abd": 0.0, "ring_abd": 0.0, "pinky_abd": 0.0})
    return out
