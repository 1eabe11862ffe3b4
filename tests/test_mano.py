"""The MANO loader on a synthetic MANO_RIGHT.pkl: the release's keys, types and shapes, written as the
release is (a protocol-2 pickle holding chumpy and old-scipy objects), read without chumpy."""

import pickle
import sys
import types

import numpy as np
import pytest

from dppipe.errors import ConfigError
from dppipe.vision import mano as M

V = 778


class _FakeModule:
    """Registers stand-in classes under the release's module names while pickling."""

    def __init__(self, classes):
        self.classes = classes  # {(module, name): cls}
        self.saved = {}

    def __enter__(self):
        for (mod, name), cls in self.classes.items():
            parts = mod.split(".")
            for i in range(1, len(parts) + 1):
                m = ".".join(parts[:i])
                self.saved.setdefault(m, sys.modules.get(m))
                if m not in sys.modules or i == len(parts):
                    sys.modules[m] = sys.modules.get(m) if (m in sys.modules and i < len(parts)) else types.ModuleType(m)
            cls.__module__, cls.__qualname__, cls.__name__ = mod, name, name
            setattr(sys.modules[mod], name, cls)
        return self

    def __exit__(self, *exc):
        for m, old in self.saved.items():
            if old is None:
                sys.modules.pop(m, None)
            else:
                sys.modules[m] = old


class Ch:  # chumpy.ch.Ch: state is its __dict__ without _parents/_cache
    def __init__(self, x):
        self.x = x
        self._dirty_vars = set()
        self._itr = None
        self._depends_on_deps = {}
        self._make_dense = False
        self._make_sparse = False

    def __getstate__(self):
        return dict(self.__dict__)


class Select:  # chumpy.reordering.Select
    def __init__(self, a, idxs, preferred_shape):
        self.a, self.idxs, self.preferred_shape = a, idxs, preferred_shape
        self._dirty_vars = set()

    def __getstate__(self):
        return dict(self.__dict__)


class csc_matrix:  # scipy.sparse.csc.csc_matrix as old scipy pickled it
    def __init__(self, dense):
        rows, cols = np.nonzero(dense.T)  # column-major order
        self._shape = dense.shape
        self.maxprint = 50
        self.indices = cols.astype(np.int32)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=dense.shape[1]))]).astype(np.int32)
        self.data = dense.T[rows, cols]

    def __getstate__(self):
        return dict(self.__dict__)


def synthetic_model(seed=0):
    """Plain arrays of a small plausible hand: joints on a fan, vertices around the bones."""
    rng = np.random.default_rng(seed)
    # 16 joints: wrist, index/middle/pinky/ring/thumb chains (MANO order)
    J = np.zeros((16, 3))
    dirs = {0: (0.95, 0.3), 1: (1.0, 0.0), 2: (0.85, -0.5), 3: (0.92, -0.25), 4: (0.6, 0.8)}
    for f in range(5):
        d = np.array([*dirs[f], 0.0])
        d /= np.linalg.norm(d)
        base = 0.03 if f == 4 else 0.09
        for k in range(3):
            J[1 + 3 * f + k] = d * (base + 0.03 * k)
    parents = np.array([4294967295, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], dtype=np.int64)
    # each vertex sits near one joint (weights one-hot to it)
    owner = rng.integers(0, 16, V)
    v_template = J[owner] + rng.normal(0, 0.004, (V, 3))
    tips = {744: (4, 0.025), 320: (0, 0.022), 443: (1, 0.024), 554: (3, 0.023), 671: (2, 0.02)}
    chain_end = {0: 3, 1: 6, 2: 9, 3: 12, 4: 15}
    for v, (f, ext) in tips.items():
        d = J[chain_end[f]] - J[chain_end[f] - 1]
        v_template[v] = J[chain_end[f]] + d / np.linalg.norm(d) * ext
        owner[v] = chain_end[f]
    weights = np.zeros((V, 16))
    weights[np.arange(V), owner] = 1.0
    J_reg = np.zeros((16, V))
    for j in range(16):
        near = np.flatnonzero(owner == j)[:4]
        J_reg[j, near] = 1.0 / len(near)
    J = J_reg @ v_template
    shapedirs20 = rng.normal(0, 1e-3, (V, 3, 20))
    idxs = np.arange(V * 3 * 20).reshape(V, 3, 20)[:, :, :10].ravel()
    return dict(
        v_template=v_template, shapedirs_full=shapedirs20, shapedirs_idxs=idxs,
        posedirs=rng.normal(0, 1e-4, (V, 3, 135)), J_regressor=J_reg, weights=weights,
        kintree_table=np.stack([parents, np.arange(16)]), hands_components=np.linalg.qr(rng.normal(size=(45, 45)))[0],
        hands_mean=rng.normal(0, 0.1, 45), f=rng.integers(0, V, (1538, 3)).astype(np.uint32), J=J,
    )


def write_release_pickle(path, m):
    with _FakeModule({("chumpy.ch", "Ch"): Ch, ("chumpy.reordering", "Select"): Select,
                      ("scipy.sparse.csc", "csc_matrix"): csc_matrix}):  # fmt: skip
        d = {
            "hands_components": m["hands_components"], "f": m["f"], "J_regressor": csc_matrix(m["J_regressor"]),
            "kintree_table": m["kintree_table"], "J": m["J"], "bs_style": "lbs", "hands_coeffs": np.zeros((1554, 45)),
            "weights": m["weights"], "posedirs": m["posedirs"], "hands_mean": m["hands_mean"],
            "v_template": m["v_template"], "bs_type": "lrotmin",
            "shapedirs": Select(Ch(m["shapedirs_full"]), m["shapedirs_idxs"], (V, 3, 10)),
        }  # fmt: skip
        path.write_bytes(pickle.dumps(d, protocol=2))
    return path


@pytest.fixture
def release(tmp_path):
    m = synthetic_model()
    return write_release_pickle(tmp_path / "MANO_RIGHT.pkl", m), m


def test_loads_the_release_format_into_plain_arrays(release):
    path, m = release
    data = M.load_mano(path)
    assert data.v_template.shape == (V, 3) and data.shapedirs.shape == (V, 3, 10)
    np.testing.assert_array_equal(data.shapedirs, m["shapedirs_full"][:, :, :10])
    np.testing.assert_allclose(data.J_regressor, m["J_regressor"])
    assert data.parents[0] == -1 and list(data.parents[1:4]) == [0, 1, 2]
    assert data.faces.shape == (1538, 3) and data.hands_mean.shape == (45,)


def test_forward_joints_in_openpose_order(release):
    import torch

    path, m = release
    data = M.load_mano(path)
    z = torch.zeros(1, 45, dtype=torch.float64)
    verts, joints = M.mano_forward(data, torch.zeros(1, 10, dtype=torch.float64), z)
    np.testing.assert_allclose(verts[0].numpy(), m["v_template"], atol=1e-12)  # zero pose, zero betas
    mano21 = np.concatenate([m["J_regressor"] @ m["v_template"], m["v_template"][list(M.FINGERTIP_VERTICES)]])
    np.testing.assert_allclose(joints[0].numpy(), mano21[list(M.MANO_TO_OPENPOSE)], atol=1e-12)
    # OpenPose 4 is the thumb tip (vertex 744), 8 the index tip (320), 20 the pinky tip (671)
    np.testing.assert_allclose(joints[0, 4].numpy(), m["v_template"][744], atol=1e-12)
    np.testing.assert_allclose(joints[0, 20].numpy(), m["v_template"][671], atol=1e-12)
    # a global rotation rotates everything rigidly about the root joint
    go = torch.tensor([[0.0, 0.0, np.pi / 2]], dtype=torch.float64)
    _, jr = M.mano_forward(data, torch.zeros(1, 10, dtype=torch.float64), z, global_orient=go)
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    root = joints[0, 0].numpy()
    np.testing.assert_allclose(jr[0].numpy(), (joints[0].numpy() - root) @ Rz.T + root, atol=1e-9)


def test_mano_hand_model_fits_betas_and_keeps_bone_lengths(release):
    import torch

    from dppipe.vision.handmodel import bone_lengths

    path, _ = release
    hand = M.ManoHand(M.load_mano(path))
    target = hand.bone_lengths() * 1.0
    fitted = M.ManoHand(M.load_mano(path), target_lengths=target)
    np.testing.assert_allclose(fitted.bone_lengths(), target, atol=5e-4)
    J = fitted.local_joints(torch.zeros(2, 45, dtype=torch.float64)).numpy()
    assert J.shape == (2, 21, 3) and np.allclose(J[:, 0], 0)
    np.testing.assert_allclose(bone_lengths(J)[0], fitted.bone_lengths(), atol=1e-9)


def test_restricted_unpickler_refuses_other_classes(tmp_path):
    class Evil:
        def __reduce__(self):
            import os

            return (os.system, ("echo pwned",))

    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps({"v_template": Evil()}, protocol=2))
    with pytest.raises(ConfigError, match="not admitted"):
        M.load_mano(p)


def test_missing_keys_and_file_are_named(tmp_path):
    p = tmp_path / "partial.pkl"
    p.write_bytes(pickle.dumps({"v_template": np.zeros((V, 3))}, protocol=2))
    with pytest.raises(ConfigError, match="lacks"):
        M.load_mano(p)
    with pytest.raises(ConfigError, match="no such MANO"):
        M.load_mano(tmp_path / "absent.pkl")


def test_the_fit_runs_with_the_mano_model(release):
    import torch

    from dppipe.vision import handmodel as hm

    path, _ = release
    hand = M.ManoHand(M.load_mano(path))
    # full skinning and the fingertips-only path agree
    pose = torch.tensor(np.random.default_rng(3).normal(0, 0.2, (2, 45)))
    b = torch.zeros(2, 10, dtype=torch.float64)
    _, full = M.mano_forward(hand.data, b, pose)
    _, tips = M.mano_forward(hand.data, b, pose, tips_only=True)
    np.testing.assert_allclose(full.numpy(), tips.numpy(), atol=1e-12)
    # joints of a known pose, seen by a camera 0.4 m away, are recovered by the same fit as the skeleton
    T = 4
    truth = pose[:1].repeat(T, 1) * 0.5
    loc = hand.local_joints(truth).numpy()
    J = loc + np.array([0.0, 0.0, 0.4])
    K = np.array([[500.0, 0, 320], [0, 500.0, 180], [0, 0, 1]])
    uv = (J @ K.T)[..., :2] / J[..., 2:3]
    obs = hm.HandObservations([uv], rel=J - J[:, :1], score=np.ones(T))
    fit = hm.fit_sequence(obs, [hm.View(K)], hand, "right", hm.FitWeights(iterations=10), init_xyz=J)
    assert fit.valid.all() and np.nanmedian(fit.reproj_px) < 1.0
    assert np.median(np.linalg.norm(fit.joints - J, axis=-1)) < 0.003
