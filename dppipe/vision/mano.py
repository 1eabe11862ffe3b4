"""The MANO hand model, loaded from the released MANO_RIGHT.pkl without chumpy or a plain pickle load.

The release is a Python 2 pickle of a dict: v_template (778, 3), shapedirs (778, 3, 10) — a chumpy
expression, `chumpy.reordering.Select` over a `chumpy.ch.Ch` —, posedirs (778, 3, 135), J_regressor
(16, 778) as a `scipy.sparse.csc_matrix`, weights (778, 16), kintree_table (2, 16), hands_components
(45, 45), hands_mean (45,), f (1538, 3), and a few more. `load_mano` reads it with
`dppipe.io.safe_pickle.safe_load`, which admits numpy only; the chumpy and scipy classes are replaced
while unpickling by inert stand-ins that keep their pickled state, which is then turned into plain
arrays (Ch -> its `x`; Select -> `a.ravel()[idxs].reshape(preferred_shape)`; csc -> dense). Any other
class stays refused.

Joints: MANO's 16 (wrist; index, middle, pinky, ring, thumb, three each) plus five fingertip vertices
(744, 320, 443, 554, 671: thumb, index, middle, ring, pinky) reordered to the OpenPose order by
`MANO_TO_OPENPOSE`.

`ManoHand` puts MANO behind the same interface as `handmodel.SkeletonModel`: one shape per sequence
(betas fitted so that MANO's bone lengths match the sequence's measured ones), and per frame a pose
(the hand's 45 axis-angle joint parameters relative to `hands_mean`) that the same fit optimises.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from dppipe.errors import ConfigError

FINGERTIP_VERTICES = (744, 320, 443, 554, 671)
"""thumb, index, middle, ring, pinky tip vertices."""
MANO_TO_OPENPOSE = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)
"""openpose_joints = mano21[MANO_TO_OPENPOSE], mano21 = 16 MANO joints + the 5 tip vertices."""
REQUIRED_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table",
                 "hands_components", "hands_mean", "f")  # fmt: skip


# --- stand-ins for chumpy and scipy while unpickling ---------------------------------------------------


class _Stub:
    """An inert object that only records the state pickle hands it."""

    kind = "?"

    def __init__(self, *args, **kwargs):
        self.state = None

    def __setstate__(self, state):
        self.state = state


def _stub(kind: str) -> type:
    return type(f"_Stub_{kind.replace('.', '_')}", (_Stub,), {"kind": kind})


_STUBS = {
    ("chumpy.ch", "Ch"): _stub("chumpy.ch.Ch"),
    ("chumpy.reordering", "Select"): _stub("chumpy.reordering.Select"),
    ("scipy.sparse.csc", "csc_matrix"): _stub("csc_matrix"),
    ("scipy.sparse._csc", "csc_matrix"): _stub("csc_matrix"),
    ("scipy.sparse.csr", "csr_matrix"): _stub("csr_matrix"),
    ("scipy.sparse._csr", "csr_matrix"): _stub("csr_matrix"),
}


def _reconstructor(cls, base, state):
    """copy_reg._reconstructor (protocol 0/1 pickles), admitted only for the stand-ins."""
    if not (isinstance(cls, type) and issubclass(cls, _Stub)):
        raise ConfigError(f"the pickle asks to reconstruct '{getattr(cls, '__name__', cls)}', which is not admitted")
    return cls()


def _replacements() -> dict:
    rep = dict(_STUBS)
    rep[("copy_reg", "_reconstructor")] = _reconstructor
    rep[("copyreg", "_reconstructor")] = _reconstructor
    # Python 2 pickles name builtins '__builtin__' (chumpy keeps a set of dirty variables)
    rep[("__builtin__", "set")] = set
    rep[("__builtin__", "frozenset")] = frozenset
    return rep


def _state(obj: _Stub) -> dict:
    st = obj.state
    if isinstance(st, tuple) and len(st) == 2 and isinstance(st[1], dict):  # (dict, slots)
        st = {**(st[0] or {}), **st[1]}
    if not isinstance(st, dict):
        raise ConfigError(f"a pickled {obj.kind} carries no readable state")
    return st


def _to_array(obj, key: str) -> np.ndarray:
    """Plain numpy array from a stand-in (recursively) or an array-like."""
    if not isinstance(obj, _Stub):
        return np.asarray(obj)
    st = _state(obj)
    if obj.kind == "chumpy.ch.Ch":
        if "x" not in st:
            raise ConfigError(f"{key}: a chumpy Ch without 'x'; it has {sorted(st)}")
        return np.array(_to_array(st["x"], key))
    if obj.kind == "chumpy.reordering.Select":
        missing = [k for k in ("a", "idxs") if k not in st]
        if missing:
            raise ConfigError(f"{key}: a chumpy Select without {missing}; it has {sorted(st)}")
        flat = _to_array(st["a"], key).ravel()[np.asarray(st["idxs"]).ravel()]
        shape = st.get("preferred_shape")
        return flat.reshape(tuple(shape)) if shape is not None else flat
    if obj.kind in ("csc_matrix", "csr_matrix"):
        shape = st.get("_shape", st.get("shape"))
        missing = [k for k, v in (("shape", shape), ("data", st.get("data")), ("indices", st.get("indices")),
                                  ("indptr", st.get("indptr"))) if v is None]  # fmt: skip
        if missing:
            raise ConfigError(f"{key}: a scipy {obj.kind} without {missing}; it has {sorted(st)}")
        data, ind, ptr = (np.asarray(st[k]) for k in ("data", "indices", "indptr"))
        dense = np.zeros(tuple(int(s) for s in shape), dtype=np.float64)
        major = np.repeat(np.arange(len(ptr) - 1), np.diff(ptr))
        if obj.kind == "csc_matrix":
            dense[ind, major] = data  # csc: indptr runs over columns, indices are rows
        else:
            dense[major, ind] = data
        return dense
    raise ConfigError(f"{key}: unsupported pickled class {obj.kind}")  # pragma: no cover


@dataclasses.dataclass(frozen=True)
class ManoData:
    v_template: np.ndarray  # (V, 3)
    shapedirs: np.ndarray  # (V, 3, B)
    posedirs: np.ndarray  # (V, 3, 135)
    J_regressor: np.ndarray  # (16, V) dense
    weights: np.ndarray  # (V, 16)
    parents: np.ndarray  # (16,), -1 for the root
    hands_components: np.ndarray  # (45, 45)
    hands_mean: np.ndarray  # (45,)
    faces: np.ndarray  # (F, 3)


def load_mano(path: str | Path | None) -> ManoData:
    """Load MANO_RIGHT.pkl (or any file of that format) with the restricted unpickler."""
    from dppipe.io.safe_pickle import safe_load

    if path is None:
        raise ConfigError("hand_model 'mano' needs 'mano_path': the MANO_RIGHT.pkl from mano.is.tue.mpg.de")
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such MANO model file")
    d = safe_load(path, replace=_replacements())
    if not isinstance(d, dict):
        raise ConfigError(f"{path}: a MANO model is a dict, got {type(d).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in d]
    if missing:
        raise ConfigError(f"{path}: MANO model lacks {missing}; keys: {sorted(d)}")
    a = {k: _to_array(d[k], f"{path}:{k}") for k in REQUIRED_KEYS}
    V = a["v_template"].shape[0]
    checks = {
        "v_template": (V, 3), "posedirs": (V, 3, 135), "J_regressor": (16, V), "weights": (V, 16),
        "kintree_table": (2, 16), "hands_components": (45, 45), "hands_mean": (45,),
    }  # fmt: skip
    bad = [f"{k} {a[k].shape} (expected {s})" for k, s in checks.items() if a[k].shape != s]
    if a["shapedirs"].ndim != 3 or a["shapedirs"].shape[:2] != (V, 3):
        bad.append(f"shapedirs {a['shapedirs'].shape} (expected ({V}, 3, B))")
    if max(FINGERTIP_VERTICES) >= V:
        bad.append(f"{V} vertices, fewer than the fingertip vertex {max(FINGERTIP_VERTICES)}")
    if bad:
        raise ConfigError(f"{path}: unexpected MANO arrays: {'; '.join(bad)}")
    parents = a["kintree_table"][0].astype(np.int64).copy()
    parents[0] = -1  # the root's entry is a large sentinel in the release
    return ManoData(
        v_template=a["v_template"].astype(np.float64), shapedirs=a["shapedirs"].astype(np.float64),
        posedirs=a["posedirs"].astype(np.float64), J_regressor=a["J_regressor"].astype(np.float64),
        weights=a["weights"].astype(np.float64), parents=parents,
        hands_components=a["hands_components"].astype(np.float64), hands_mean=a["hands_mean"].astype(np.float64),
        faces=a["f"].astype(np.int64),
    )  # fmt: skip


# --- forward (torch) -----------------------------------------------------------------------------------


def _rodrigues(v):
    from dppipe.vision.handmodel import axis_angle_to_matrix

    return axis_angle_to_matrix(v)


def mano_forward(m: ManoData, betas, pose, global_orient=None, transl=None, tips_only: bool = False):
    """MANO in torch (float64). betas (B, nb), pose (B, 45) axis-angle of the 15 finger joints (full,
    not relative to hands_mean), global_orient (B, 3), transl (B, 3) ->
    (vertices (B, V, 3), joints (B, 21, 3) in OpenPose order). `tips_only` skins only the five
    fingertip vertices (what the joints need); the vertices returned are then those five."""
    import torch

    dt = torch.float64
    Bn = pose.shape[0]
    if global_orient is None:
        global_orient = torch.zeros(Bn, 3, dtype=dt)
    nb = betas.shape[-1]
    sd = torch.as_tensor(m.shapedirs[..., :nb], dtype=dt)
    v_shaped = torch.as_tensor(m.v_template, dtype=dt) + torch.einsum("vcb,nb->nvc", sd, betas)  # (B, V, 3)
    Jr = torch.as_tensor(m.J_regressor, dtype=dt)
    J = torch.einsum("jv,nvc->njc", Jr, v_shaped)  # (B, 16, 3)
    full = torch.cat([global_orient, pose], dim=1).reshape(Bn, 16, 3)
    R = _rodrigues(full)  # (B, 16, 3, 3)
    eye = torch.eye(3, dtype=dt)
    feat = (R[:, 1:] - eye).reshape(Bn, -1)  # (B, 135)
    vid = list(FINGERTIP_VERTICES) if tips_only else slice(None)
    v_posed = v_shaped[:, vid] + torch.einsum("vck,nk->nvc", torch.as_tensor(m.posedirs[vid], dtype=dt), feat)
    # forward kinematics over the tree
    G = [None] * 16
    for j in range(16):
        p = int(m.parents[j])
        rel = J[:, j] - (J[:, p] if p >= 0 else 0)
        top = torch.cat([R[:, j], rel[..., None]], dim=2)  # (B, 3, 4)
        Tj = torch.cat([top, torch.tensor([0, 0, 0, 1.0], dtype=dt).expand(Bn, 1, 4)], dim=1)
        G[j] = Tj if p < 0 else G[p] @ Tj
    Gs = torch.stack(G, dim=1)  # (B, 16, 4, 4)
    posed_J = Gs[..., :3, 3]
    # skinning with the rest joints removed
    corr = Gs[..., :3, :3] @ J[..., None]  # (B, 16, 3, 1)
    A = Gs.clone()
    A[..., :3, 3] = Gs[..., :3, 3] - corr[..., 0]
    W = torch.as_tensor(m.weights[vid], dtype=dt)
    Tv = torch.einsum("vj,njab->nvab", W, A)  # (B, V, 4, 4)
    verts = (Tv[..., :3, :3] @ v_posed[..., None])[..., 0] + Tv[..., :3, 3]
    if transl is not None:
        verts = verts + transl[:, None]
        posed_J = posed_J + transl[:, None]
    tips = verts if tips_only else verts[:, list(FINGERTIP_VERTICES)]
    joints21 = torch.cat([posed_J, tips], dim=1)[:, list(MANO_TO_OPENPOSE)]
    return verts, joints21


class ManoHand:
    """MANO behind the fit's hand-model interface: pose (T, 45) = offsets from `hands_mean`."""

    name = "mano"
    n_pose = 45

    def __init__(self, data: ManoData, betas: np.ndarray | None = None, target_lengths: np.ndarray | None = None):
        self.data = data
        nb = data.shapedirs.shape[-1]
        self.betas = np.zeros(nb) if betas is None else np.asarray(betas, np.float64)
        if target_lengths is not None:
            self.betas = self.fit_betas(np.asarray(target_lengths, np.float64))
        self._frame = self._palm_frame()

    def _raw_joints(self, pose):
        import torch

        b = torch.as_tensor(self.betas, dtype=torch.float64).expand(pose.shape[0], -1)
        mean = torch.as_tensor(self.data.hands_mean, dtype=torch.float64)
        _, J = mano_forward(self.data, b, pose + mean, tips_only=True)
        return J

    def _palm_frame(self) -> np.ndarray:
        """Rotation taking MANO's own axes to the hand-local frame of `handmodel` (x distal, y radial,
        z dorsal), from the mean pose's joints."""
        import torch

        from dppipe.vision.handmodel import palm_frame

        J = self._raw_joints(torch.zeros(1, 45, dtype=torch.float64))[0].numpy()
        return palm_frame(J[None])[0]  # columns: local axes in MANO coordinates

    def local_joints(self, pose):
        """(T, 45) torch -> (T, 21, 3) hand-local right-hand coordinates, wrist at the origin."""
        import torch

        J = self._raw_joints(pose)
        J = J - J[:, :1]
        F = torch.as_tensor(self._frame, dtype=torch.float64)
        return J @ F  # coordinates along the local axes

    def pose_prior(self, pose):
        return pose * 0.3  # a weak pull towards the mean pose

    def init_pose(self, local: np.ndarray) -> np.ndarray:
        return np.zeros((local.shape[0], 45))

    def rest_local(self) -> np.ndarray:
        import torch

        return self.local_joints(torch.zeros(1, 45, dtype=torch.float64))[0].numpy()

    def bone_lengths(self) -> np.ndarray:
        from dppipe.vision.handmodel import bone_lengths

        return bone_lengths(self.rest_local()[None])[0]

    def fit_betas(self, target: np.ndarray, iterations: int = 200) -> np.ndarray:
        """Betas whose mean-pose bone lengths best match `target` (20,) metres (small L2 on betas)."""
        import torch

        from dppipe.vision.handmodel import BONES

        nb = self.data.shapedirs.shape[-1]
        b = torch.zeros(1, nb, dtype=torch.float64, requires_grad=True)
        mean = torch.as_tensor(self.data.hands_mean, dtype=torch.float64)[None]
        tgt = torch.as_tensor(target, dtype=torch.float64)
        par = [a for a, _ in BONES]
        chi = [c for _, c in BONES]
        opt = torch.optim.LBFGS([b], max_iter=iterations, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            _, J = mano_forward(self.data, b, torch.zeros(1, 45, dtype=torch.float64) + mean, tips_only=True)
            L = (J[0, chi] - J[0, par]).norm(dim=-1)
            loss = (((L - tgt) / 0.005) ** 2).sum() + 1e-2 * (b**2).sum()
            loss.backward()
            return loss

        opt.step(closure)
        return b.detach().numpy()[0]
