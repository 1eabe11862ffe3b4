"""Tiny synthetic episodes shaped like extraction artifacts, for tests and benchmarks.

Each episode: one or two objects on a table; the hand starts at a random pose, reaches the target
object along a smooth path, closes its fingers and lifts; fingertips touching the object are the
contacts. The object points and the hand share the camera (world) frame, so a policy must read the
object tokens to know where to reach.
"""

from __future__ import annotations

import numpy as np

from dppipe.policy.tokenize import EpisodeData

_TEXTS = ("pick up the {} and place it in the bin", "grasp the {}")
_NAMES = ("bottle", "box", "ball", "towel", "teddy bear")
# fingertip offsets from the wrist, open hand (m), camera frame
_OPEN = np.array([[0.0, 0.0, 0.0], [0.05, -0.03, 0.02], [0.03, -0.09, 0.0], [0.01, -0.10, 0.0],
                  [-0.01, -0.09, 0.0], [-0.03, -0.07, 0.0]])


def make_episode(rng: np.random.Generator, name: str, T: int = 40, contacts: bool = True,
                 n_objects: int | None = None) -> EpisodeData:
    k = int(rng.integers(1, 3)) if n_objects is None else n_objects
    names = list(rng.choice(_NAMES, size=k, replace=False))
    centres = np.stack([[rng.uniform(-0.15, 0.15), rng.uniform(0.05, 0.15), rng.uniform(0.45, 0.6)]
                        for _ in range(k)])
    sizes = rng.uniform(0.02, 0.04, size=k)
    pts = np.zeros((T, k, 128, 3), np.float32)
    unit = rng.standard_normal((k, 128, 3))
    unit /= np.linalg.norm(unit, axis=-1, keepdims=True)
    start = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.1, 0.0), rng.uniform(0.35, 0.45)])
    target = centres[0] + np.array([0.0, -0.02, 0.0])
    s = np.linspace(0, 1, T)
    reach = np.clip(s / 0.6, 0, 1)
    reach = 3 * reach**2 - 2 * reach**3  # smooth
    lift = np.clip((s - 0.75) / 0.25, 0, 1)
    wrist = start + reach[:, None] * (target - start) + lift[:, None] * np.array([0, -0.1, 0])
    close = np.clip((s - 0.55) / 0.2, 0, 1)
    kp = np.zeros((T, 6, 3))
    for t in range(T):
        tips = _OPEN[1:] * (1 - 0.5 * close[t])
        kp[t, 0] = wrist[t]
        kp[t, 1:] = wrist[t] + tips
    for j in range(k):
        c = np.broadcast_to(centres[j], (T, 3)).copy()
        if j == 0:
            c = c + lift[:, None] * np.array([0, -0.1, 0])
        pts[:, j] = (c[:, None, :] + sizes[j] * unit[j][None]).astype(np.float32)
    con = None
    if contacts:
        d = np.linalg.norm(kp[:, 1:] - pts[:, :1].mean(2), axis=-1)  # (T, 5)
        con = ((d < 0.08) & (close[:, None] > 0.5)).astype(np.uint8)
    instr = str(rng.choice(_TEXTS)).format(names[0])
    return EpisodeData(name=name, keypoints=kp.astype(np.float32), instruction=instr,
                       points=pts, obj_valid=np.ones((T, k), bool), obj_names=names, contacts=con)


def make_episodes(n: int, seed: int = 0, T: int = 40, contacts: bool = True) -> list[EpisodeData]:
    rng = np.random.default_rng(seed)
    return [make_episode(rng, f"ep{i:03d}", T=T, contacts=contacts) for i in range(n)]


def make_arrays(n: int = 8, seed: int = 0, T: int = 40, contacts: bool = True, val_fraction: float = 0.25):
    """A tokenized dataset (arrays, attrs) of `n` synthetic episodes, with the hashed stand-in embedder."""
    from dppipe.policy.language import hashed_embed
    from dppipe.policy.tokenize import tokenize

    return tokenize(make_episodes(n, seed, T, contacts), embed=hashed_embed, val_fraction=val_fraction, seed=seed)
