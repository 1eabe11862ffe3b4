"""Writes `human_hand.xml`: a right human hand with MANO's kinematic topology and one smooth skin.

Run `python -m dppipe.robot.assets.make_human_hand` (needs scikit-image, only here, at build time).

Kinematics: wrist (a free body welded to a mocap body), thumb CMC (flexion + abduction), MCP, IP;
fingers MCP (flexion + abduction), PIP, DIP: 20 position-controlled joints, 21 keypoints (bodies'
origins + tip sites, MediaPipe order). The keypoints follow the definition MediaPipe/OpenPose/MANO users
expect: the wrist is the wrist joint centre at the base of the palm (the palm body's origin), and each
tip site lies on the skin at the end of the finger, as MANO's fingertip vertices 744/320/443/554/671 do:
the distal segment's length plus the radius of its rounded end (`tip_on_skin`). Adult proportions
(palm 95 mm wrist->middle MCP, middle finger 45/28/24 mm, from anthropometric hand surveys, e.g.
Buchholz et al. 1992 segment-length ratios of a ~190 mm hand) that differ from the robot hand's
(index 32.1 + 45.3 mm, palm 106 mm): that difference is the embodiment gap.

Skin: one mesh made once by marching cubes on a smooth-union signed distance field of the rest pose
(capsule phalanges, a rounded-box palm, a thenar pad, and a tapered forearm of elliptical section that ends
at the wrist; the smooth union makes the webbing), its faces wound outwards, Taubin-smoothed, and bound to
the bones with distance-based linear-blend weights; MuJoCo's <skin> deforms it with the bodies every frame.
Collision geoms are capsules in geom group 3 (hidden when rendering); they move objects (contype 2 /
conaffinity 1, like the robot).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

HERE = Path(__file__).parent

FINGERS = {  # name: MCP position in the hand frame, splay (rad), segment lengths, radius
    "index": ((0.0, 0.028, 0.092), 0.10, (0.042, 0.025, 0.021), 0.0088),
    "middle": ((0.0, 0.008, 0.095), 0.0, (0.046, 0.028, 0.023), 0.0092),
    "ring": ((0.0, -0.012, 0.090), -0.10, (0.043, 0.027, 0.022), 0.0086),
    "pinky": ((0.0, -0.030, 0.080), -0.22, (0.034, 0.020, 0.019), 0.0076),
}
THUMB_CMC = (0.010, 0.020, 0.022)
THUMB_DIR = (0.35, 0.72, 0.60)
THUMB_LEN = (0.046, 0.032, 0.026)
THUMB_R = 0.0105
FOREARM = 0.17
# The forearm's half-width (radial-ulnar, y) and half-thickness (palmar-dorsal, x) at the wrist and 17 cm
# up the arm: a real wrist is about 58 x 38 mm (flatter than the forearm, much thinner than wide), the
# forearm 66 x 50 mm; its distal end lies 5 mm past the wrist joint, where the palm (26 mm thick) takes
# over. An earlier round 48-50 mm forearm tube whose end reached 34 mm into the palm made the wrist a
# thick bulge over the base of the palm, and MediaPipe put its wrist landmark at the bulge's distal edge,
# 12 mm distal of the joint.
FOREARM_HALF_WRIST = (0.029, 0.019)
FOREARM_HALF_PROX = (0.033, 0.025)
FOREARM_END_R = 0.008
WRIST_END = 0.005
HAND_NAMES = ("thumb", "index", "middle", "ring", "pinky")


def _rot_to(d, x_hint=(1.0, 0.0, 0.0)) -> np.ndarray:
    z = np.asarray(d, float)
    z /= np.linalg.norm(z)
    x = np.asarray(x_hint, float) - z * (np.asarray(x_hint) @ z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _quat(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.ravel(v))


def chains() -> dict[str, list[tuple[np.ndarray, np.ndarray, float, float]]]:
    """Per finger: segments (start, end, r_start, r_end) in the hand frame at the rest pose."""
    out = {}
    for name, (mcp, splay, lens, r) in FINGERS.items():
        d = np.array([0.0, np.sin(splay), np.cos(splay)])
        p = np.array(mcp, float)
        segs = []
        for i, L in enumerate(lens):
            q = p + d * L
            segs.append((p, q, r * (1 - 0.07 * i), r * (1 - 0.07 * (i + 1))))
            p = q
        out[name] = segs
    d = np.asarray(THUMB_DIR, float) / np.linalg.norm(THUMB_DIR)
    p = np.array(THUMB_CMC, float)
    segs = []
    for i, L in enumerate(THUMB_LEN):
        q = p + d * L
        r0 = THUMB_R * (1.25 if i == 0 else 1 - 0.08 * i)
        segs.append((p, q, r0, THUMB_R * (1 - 0.08 * (i + 1))))
        p = q
    out["thumb"] = segs
    return out


# ---- the signed distance field of the rest pose ------------------------------------------------------


def _sd_round_cone(P, a, b, ra, rb):
    ba = b - a
    L = np.linalg.norm(ba)
    t = np.clip(((P - a) @ ba) / (L * L), 0, 1)
    r = ra + (rb - ra) * t
    return np.linalg.norm(P - (a + t[:, None] * ba), axis=1) - r


def _sd_round_box(P, c, half, r):
    q = np.abs(P - c) - (np.asarray(half) - r)
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0) - r


def _sd_forearm(P):
    """The forearm: an elliptical cross-section (wider than thick), tapering from the forearm to the
    wrist, its distal end rounded at `WRIST_END` just past the wrist joint, so the hand's silhouette
    narrows and thins at the wrist as a real one does (the palm blends into it by the smooth union)."""
    z = P[:, 2]
    t = np.clip((WRIST_END - z) / (WRIST_END + FOREARM), 0.0, 1.0)  # 0 at the wrist end, 1 proximally
    (w0, h0), (w1, h1) = FOREARM_HALF_WRIST, FOREARM_HALF_PROX
    ay = w0 + (w1 - w0) * t  # half-width (radial-ulnar)
    ax = h0 + (h1 - h0) * t  # half-thickness (palmar-dorsal)
    r = FOREARM_END_R
    # an extruded, rounded ellipse: its section shrunk by r, its ends pulled in by r, then inflated by r
    sec = (np.hypot(P[:, 0] / ax, P[:, 1] / ay) - 1.0) * np.minimum(ax, ay) + r
    ends = np.maximum(z - (WRIST_END - r), (-FOREARM + r) - z)
    q = np.stack([sec, ends], 1)
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0) - r


def _smin(a, b, k):
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0, 1)
    return b + (a - b) * h - k * h * (1 - h)


def sdf(P: np.ndarray) -> np.ndarray:
    ch = chains()
    palm = _sd_round_box(P, np.array([0.0, -0.001, 0.047]), (0.0135, 0.040, 0.050), 0.012)
    d = palm
    d = _smin(d, _sd_forearm(P), 0.015)
    for name in ("index", "middle", "ring", "pinky"):
        f = np.min([_sd_round_cone(P, *s) for s in ch[name]], axis=0)
        d = _smin(d, f, 0.007)
    th = np.min([_sd_round_cone(P, *s) for s in ch["thumb"]], axis=0)
    d = _smin(d, th, 0.012)
    return d


def build_mesh(step: float = 0.003):
    import trimesh
    from skimage.measure import marching_cubes

    lo = np.array([-0.035, -0.075, -FOREARM - 0.035])
    hi = np.array([0.075, 0.115, 0.21])
    axes = [np.arange(lo[i], hi[i] + step, step) for i in range(3)]
    G = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    vol = sdf(G.reshape(-1, 3)).reshape(G.shape[:3])
    verts, faces, _, _ = marching_cubes(vol, 0.0, spacing=(step, step, step))
    verts += lo
    mesh = trimesh.Trimesh(verts, faces, process=True)
    if mesh.volume < 0:
        # marching cubes winds its triangles for the side of higher values, the outside of a signed distance
        # field: turned inside out, the renderer culls the skin's near side and draws its far side, so the
        # camera sees the palm through the back of the hand (and depth and stereo see the far surface)
        mesh.invert()
    trimesh.smoothing.filter_taubin(mesh, iterations=10)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def bone_weights(V: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Linear-blend weights: soft-min of the distance to each bone's segment, top 3 per vertex."""
    ch = chains()
    bones, dists = [], []
    palm = _sd_round_box(V, np.array([0.0, -0.001, 0.047]), (0.0135, 0.040, 0.050), 0.012)
    fore = _sd_forearm(V)
    bones.append("hh_palm")
    dists.append(np.minimum(palm, fore) + 0.004)
    for name, segs in ch.items():
        for i, s in enumerate(segs):
            bones.append(f"hh_{name}{i + 1}")
            dists.append(_sd_round_cone(V, *s))
    D = np.stack(dists, 1)
    W = np.exp(-(D - D.min(1, keepdims=True)) / 0.0035)
    top = np.argsort(-W, axis=1)[:, :3]
    mask = np.zeros_like(W, bool)
    np.put_along_axis(mask, top, True, axis=1)
    W = np.where(mask & (W > 0.02), W, 0)
    W /= W.sum(1, keepdims=True)
    out = {}
    for j, b in enumerate(bones):
        ids = np.nonzero(W[:, j])[0]
        out[b] = (ids, W[ids, j])
    return out


# ---- MJCF ---------------------------------------------------------------------------------------------


def tip_on_skin(length: float, r_end: float) -> float:
    """Distance from the distal joint to the fingertip on the skin along the segment's axis: the skin's
    distal segment is a round cone ending in a cap of radius `r_end` centred `length` from the joint, so
    its end is `length + r_end` out (the marching-cubes mesh, Taubin-smoothed and rendered with
    inflate 0.0005, ends within 0.5 mm of that)."""
    return float(length + r_end)


def _finger_xml(name, segs, indent) -> tuple[str, list[str]]:
    (mcp, splay, lens, r) = FINGERS[name]
    d = np.array([0.0, np.sin(splay), np.cos(splay)])
    R = _rot_to(d)
    joints = [f"hh_{name}_abd", f"hh_{name}_mcp", f"hh_{name}_pip", f"hh_{name}_dip"]
    xml = (
        f'{indent}<body name="hh_{name}1" pos="{_f(mcp)}" quat="{_f(_quat(R))}">\n'
        f'{indent}  <joint name="{joints[0]}" class="hh_abd" axis="1 0 0"/>\n'
        f'{indent}  <joint name="{joints[1]}" class="hh_flex" axis="0 1 0"/>\n'
        f'{indent}  <geom class="hh_col" fromto="0 0 0 0 0 {lens[0]}" size="{segs[0][2]:.4f}"/>\n'
        f'{indent}  <body name="hh_{name}2" pos="0 0 {lens[0]}">\n'
        f'{indent}    <joint name="{joints[2]}" class="hh_flex" axis="0 1 0"/>\n'
        f'{indent}    <geom class="hh_col" fromto="0 0 0 0 0 {lens[1]}" size="{segs[1][2]:.4f}"/>\n'
        f'{indent}    <body name="hh_{name}3" pos="0 0 {lens[1]}">\n'
        f'{indent}      <joint name="{joints[3]}" class="hh_flex" axis="0 1 0"/>\n'
        f'{indent}      <geom class="hh_col" fromto="0 0 0 0 0 {lens[2] - segs[2][3]}" size="{segs[2][2]:.4f}"/>\n'
        f'{indent}      <site name="hh_{name}_tip" pos="0 0 {tip_on_skin(lens[2], segs[2][3]):.6g}" size="0.003"/>\n'
        f"{indent}    </body>\n{indent}  </body>\n{indent}</body>\n"
    )
    return xml, joints


def _thumb_xml(segs, indent) -> tuple[str, list[str]]:
    R = _rot_to(THUMB_DIR, x_hint=(1.0, -0.3, 0.0))
    L = THUMB_LEN
    joints = ["hh_thumb_cmc_abd", "hh_thumb_cmc", "hh_thumb_mcp", "hh_thumb_ip"]
    xml = (
        f'{indent}<body name="hh_thumb1" pos="{_f(THUMB_CMC)}" quat="{_f(_quat(R))}">\n'
        f'{indent}  <joint name="{joints[0]}" class="hh_tabd" axis="0 1 0"/>\n'
        f'{indent}  <joint name="{joints[1]}" class="hh_tflex" axis="1 0 0"/>\n'
        f'{indent}  <geom class="hh_col" fromto="0 0 0 0 0 {L[0]}" size="{segs[0][3]:.4f}"/>\n'
        f'{indent}  <body name="hh_thumb2" pos="0 0 {L[0]}">\n'
        f'{indent}    <joint name="{joints[2]}" class="hh_tflex" axis="1 0 0"/>\n'
        f'{indent}    <geom class="hh_col" fromto="0 0 0 0 0 {L[1]}" size="{segs[1][2]:.4f}"/>\n'
        f'{indent}    <body name="hh_thumb3" pos="0 0 {L[1]}">\n'
        f'{indent}      <joint name="{joints[3]}" class="hh_tflex" axis="1 0 0"/>\n'
        f'{indent}      <geom class="hh_col" fromto="0 0 0 0 0 {L[2] - segs[2][3]}" size="{segs[2][2]:.4f}"/>\n'
        f'{indent}      <site name="hh_thumb_tip" pos="0 0 {tip_on_skin(L[2], segs[2][3]):.6g}" size="0.003"/>\n'
        f"{indent}    </body>\n{indent}  </body>\n{indent}</body>\n"
    )
    return xml, joints


def build(skin: bool = True, step: float = 0.003) -> str:
    import mujoco

    ch = chains()
    parts, joints = [], []
    x, j = _thumb_xml(ch["thumb"], "      ")
    parts.append(x)
    joints += j
    for n in ("index", "middle", "ring", "pinky"):
        x, j = _finger_xml(n, ch[n], "      ")
        parts.append(x)
        joints += j
    acts = "\n".join(
        f'    <position name="act_{jn}" joint="{jn}" class="{"hh_act_abd" if "abd" in jn else "hh_act"}"/>'
        for jn in joints
    )
    body = f"""
  <default>
    <default class="human">
      <geom type="capsule" contype="2" conaffinity="1" group="3" rgba="0.9 0.7 0.6 0.3" density="1000"
            friction="1.5 0.02 0.0002" condim="4" solref="0.006 1" solimp="0.95 0.99 0.001 0.5 2"/>
      <default class="hh_col"/>
      <default class="hh_flex"><joint range="-0.15 1.7" damping="0.05" armature="0.0005"/></default>
      <default class="hh_abd"><joint range="-0.3 0.3" damping="0.05" armature="0.0005"/></default>
      <default class="hh_tflex"><joint range="-0.4 1.3" damping="0.05" armature="0.0005"/></default>
      <default class="hh_tabd"><joint range="-0.4 1.4" damping="0.05" armature="0.0005"/></default>
      <default class="hh_act"><position kp="8" kv="0.12" forcerange="-1.5 1.5"/></default>
      <default class="hh_act_abd"><position kp="4" kv="0.08" forcerange="-0.6 0.6"/></default>
    </default>
  </default>
  <worldbody>
    <body name="human_mocap" mocap="true" pos="0 0 0.5"/>
    <body name="hh_palm" pos="0 0 0.5" childclass="human" gravcomp="1">
      <freejoint name="hh_free"/>
      <inertial pos="0 0 0.04" mass="0.45" diaginertia="6e-4 5e-4 2e-4"/>
      <geom name="hh_palm_col" type="box" pos="0 0 0.047" size="0.014 0.040 0.048"/>
      <geom name="hh_forearm" type="capsule" fromto="0 0 -0.02 0 0 {-FOREARM}" size="0.026" contype="0" conaffinity="0"/>
      <site name="hh_wrist" pos="0 0 0" size="0.004"/>
{"".join(parts)}    </body>
  </worldbody>
  <equality>
    <weld name="hh_weld" body1="human_mocap" body2="hh_palm" solref="0.005 1" solimp="0.95 0.99 0.001 0.5 2"/>
  </equality>
  <actuator>
{acts}
  </actuator>
"""
    xml = f'<mujoco model="human_hand">\n<!--{__doc__}-->\n  <compiler angle="radian" autolimits="true"/>{body}</mujoco>\n'
    if not skin:
        return xml
    # bind pose: the bodies at qpos0 with the palm at the origin
    m = mujoco.MjModel.from_xml_string(xml.replace('pos="0 0 0.5"', 'pos="0 0 0"'))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    V, F = build_mesh(step)
    weights = bone_weights(V)
    bones = []
    for b, (ids, w) in weights.items():
        if not len(ids):
            continue
        bid = m.body(b).id
        bones.append(
            f'      <bone body="{b}" bindpos="{_f(d.xpos[bid])}" bindquat="{_f(d.xquat[bid])}" '
            f'vertid="{" ".join(map(str, ids))}" vertweight="{" ".join(f"{x:.4f}" for x in w)}"/>'
        )
    skin_xml = (
        f'  <deformable>\n    <skin name="hh_skin" rgba="0.87 0.68 0.57 1" inflate="0.0005" '
        f'vertex="{" ".join(f"{x:.5f}" for x in V.ravel())}" face="{" ".join(map(str, F.ravel()))}">\n'
        + "\n".join(bones)
        + "\n    </skin>\n  </deformable>\n"
    )
    return xml.replace("</mujoco>\n", skin_xml + "</mujoco>\n")


def main() -> None:
    (HERE / "human_hand.xml").write_text(build())


if __name__ == "__main__":
    main()
