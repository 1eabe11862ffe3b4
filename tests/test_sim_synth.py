"""Synthetic human demonstrations: what is written, that it ingests, determinism, ground-truth contacts."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
zarr = pytest.importorskip("zarr")

from dppipe.errors import ConfigError  # noqa: E402
from dppipe.io.sidecar import Sidecar  # noqa: E402
from dppipe.sim.synth import synthesize  # noqa: E402

RES = (64, 36)


@pytest.fixture(scope="module")
def ball_episode(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    calls = []
    eps = synthesize(out, objects=["ball"], episodes=1, seed=1, resolution=RES, progress=lambda *a: calls.append(a))
    assert calls == [(1, 1, eps[0].name)]
    return out, eps[0]


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_episode_files_and_sidecar(ball_episode):
    _, ep = ball_episode
    assert {"episode.json", "left.mp4", "right.mp4", "ground_truth.zarr"} <= {p.name for p in ep.iterdir()}
    sc = Sidecar.model_validate_json((ep / "episode.json").read_text())
    assert sc.layout == "stereo_pair" and sc.image_size == RES and sc.stereo.baseline() == pytest.approx(0.12)
    assert sc.instruction == "pick the ball and place it in the bowl"
    assert sc.objects[0] == "ball" and sc.prompts and sc.prompts[0].name == "ball"
    g = zarr.open_group(str(ep / "ground_truth.zarr"), mode="r")
    T = g["joints"].shape[0]
    assert g["joints"].shape == (T, 21, 3) and g["keypoints"].shape == (T, 6, 3) and g["contacts"].shape == (T, 5)
    assert g["masks"].shape == (T, 1, RES[1], RES[0]) and g["depth_mm"].shape == (T, RES[1], RES[0])
    assert np.array_equal(g["keypoints"][:], g["joints"][:][:, [0, 4, 8, 12, 16, 20]])
    # the prompt box contains the first-frame mask
    x0, y0, x1, y1 = sc.prompts[0].box
    ys, xs = np.nonzero(g["masks"][0, 0])
    assert x0 <= xs.min() and xs.max() <= x1 and y0 <= ys.min() and ys.max() <= y1
    # camera frame: everything is in front of the camera
    assert (g["object_positions"][:][:, 0, 2] > 0.2).all() and (g["joints"][:][:, :, 2] > 0.1).all()
    assert g.attrs["success"] is True


def test_episode_ingests(ball_episode, tmp_path):
    from dppipe.io.video import open_source
    from dppipe.store import Store
    from dppipe.testing import ingest_folder

    out, ep = ball_episode
    store = Store(tmp_path / "cache")
    keys = ingest_folder(store, out)
    src = open_source(store.open("ingest", keys[ep.name]))
    g = zarr.open_group(str(ep / "ground_truth.zarr"), mode="r")
    assert src.n_frames == g["joints"].shape[0] and src.size == RES and src.stereo is not None


def test_contacts_agree_with_fingertip_distances(ball_episode):
    """A finger in contact has its tip near the ball's surface; a tip far from it is never in contact."""
    _, ep = ball_episode
    g = zarr.open_group(str(ep / "ground_truth.zarr"), mode="r")
    joints, contacts, centre = g["joints"][:], g["contacts"][:], g["object_positions"][:][:, 0]
    tips = joints[:, [4, 8, 12, 16, 20]]
    gap = np.linalg.norm(tips - centre[:, None], axis=-1) - 0.0335  # (T, 5) tip to ball surface
    assert contacts.sum() > 20  # the ball is held for a while
    assert (gap[contacts == 1] < 0.03).all()
    assert (contacts[gap > 0.05] == 0).all()


def test_same_seed_same_bytes_other_seed_differs(ball_episode, tmp_path):
    from dppipe.sim.synth import plan_episode

    _, ep = ball_episode
    again = synthesize(tmp_path / "a", objects=["ball"], episodes=1, seed=1, resolution=RES)[0]
    assert _digest(again) == _digest(ep)
    a, b = plan_episode(0, "pick-place", ["ball"], 1, False), plan_episode(0, "pick-place", ["ball"], 2, False)
    assert a.placements != b.placements and a.appearance != b.appearance


def test_ground_truth_alone_has_the_filmed_episodes_arrays(ball_episode, tmp_path):
    """videos=False skips the RGB views: no videos, no sidecar, and the same ground truth, array for array."""
    import json

    _, ep = ball_episode
    bare = synthesize(tmp_path / "gt", objects=["ball"], episodes=1, seed=1, resolution=RES, videos=False)[0]
    assert bare.name == ep.name and {p.name for p in bare.iterdir()} == {"ground_truth.zarr"}
    a = zarr.open_group(str(ep / "ground_truth.zarr"), mode="r")
    b = zarr.open_group(str(bare / "ground_truth.zarr"), mode="r")
    assert sorted(a.array_keys()) == sorted(b.array_keys())
    for k in a.array_keys():
        assert np.array_equal(a[k][...], b[k][...]), k
    assert a.attrs["videos"] is True and b.attrs["videos"] is False
    assert json.loads((tmp_path / "gt" / "synth.json").read_text())["videos"] is False


def test_workers_write_the_same_episodes_as_one_process(ball_episode, tmp_path):
    """workers=2 synthesizes in two spawned processes; an episode depends only on the seed and its index,
    so the folders come back in index order and episode 0 holds the arrays one process wrote for it (the
    fixture, filmed: the ground truth alone has the same arrays)."""
    from dppipe.sim.synth import plan_episode

    _, ep = ball_episode
    calls = []
    two = synthesize(tmp_path / "two", objects=["ball"], episodes=2, seed=1, resolution=RES, videos=False,
                     workers=2, progress=lambda *a: calls.append(a))
    assert [p.name for p in two] == [plan_episode(i, "pick-place", ["ball"], 1, False).name for i in range(2)]
    assert two[0].name == ep.name and sorted(c[0] for c in calls) == [1, 2] and {c[1] for c in calls} == {2}
    a = zarr.open_group(str(ep / "ground_truth.zarr"), mode="r")
    b = zarr.open_group(str(two[0] / "ground_truth.zarr"), mode="r")
    for k in a.array_keys():
        assert np.array_equal(a[k][...], b[k][...]), k
    assert {k: v for k, v in a.attrs.items() if k != "videos"} == {k: v for k, v in b.attrs.items() if k != "videos"}
    assert zarr.open_group(str(two[1] / "ground_truth.zarr"), mode="r")["keypoints"].shape[0] > 10
    with pytest.raises(ConfigError, match="workers"):
        synthesize(tmp_path / "bad", objects=["ball"], workers=0)


def test_diverse_mode_writes_captioned_episodes(tmp_path):
    from dppipe.sim.synth import plan_episode

    plans = [plan_episode(i, "pick-place", ["box", "ball"], 0, True) for i in range(12)]
    assert len({p.kind for p in plans}) >= 4 and all(p.name.startswith("diverse_") for p in plans)
    eps = synthesize(tmp_path, objects=["box", "ball"], episodes=1, seed=0, diverse=True, resolution=(32, 18))
    text = Sidecar.model_validate_json((eps[0] / "episode.json").read_text()).instruction
    assert text == plans[0].instruction
    assert any(w in text for w in ("reach", "pick up", "push", "move", "put"))


def test_fingers_close_until_they_touch_or_stay_clear(ball_episode):
    """Through the grasp each finger either touches the ball nearly all the time (it closed until its
    fingertip met it; it lets go as the hand opens) or stays clear of it (it found nothing and curled
    in): none hovers at the surface."""
    _, ep = ball_episode
    g = zarr.open_group(str(ep / "ground_truth.zarr"), mode="r")
    joints, contacts, centre = g["joints"][:], g["contacts"][:], g["object_positions"][:][:, 0]
    held = np.flatnonzero(contacts.sum(1) >= 3)
    a, b = held[0], held[-1]
    frac = contacts[a:b].mean(0)
    gap = np.linalg.norm(joints[a:b][:, [4, 8, 12, 16, 20]] - centre[a:b, None], axis=-1) - 0.0335
    assert ((frac > 0.9) | (frac < 0.05)).all(), frac
    assert frac[0] > 0.9 and (frac > 0.9).sum() >= 3
    assert (np.median(gap[:, frac < 0.05], axis=0) > 0.015).all()
    # one contact per finger and grasp: no flicker, no touching again while the hand opens and leaves
    starts = (np.diff(contacts.astype(int), axis=0) == 1).sum(0) + contacts[0]
    assert (starts <= 1).all(), starts


def _ball_demo():
    from dppipe.sim.synth import Demo, HumanHand, plan_episode
    from dppipe.sim import world as W

    plan = plan_episode(0, "pick-place", ["ball"], 1, False)
    scene = W.Scene(plan.placements, agent="human", appearance=plan.appearance, camera=W.Camera(32, 18),
                    human=HumanHand())
    return Demo(scene, render=False)


def test_the_hold_needs_the_thumb_and_lets_go_when_it_slips(monkeypatch):
    """The weld that stands in for skin friction engages only on an opposed grasp (thumb and a finger);
    fingers alone carry nothing, and a hold whose thumb has lost the object for longer than the grace
    period lets go (the grasp slipped), except while the hand is opening."""
    from dppipe.sim.synth import THUMB_GRACE_S

    demo = _ball_demo()
    eq = demo.hold_eq
    touching = {"c": np.array([0, 1, 1, 1, 0], np.uint8)}
    monkeypatch.setattr(demo, "contacts", lambda: touching["c"].copy())
    assert not demo.grip(True, 0.01) and not demo.data.eq_active[eq]  # fingers only: no hold
    touching["c"] = np.array([1, 1, 0, 0, 0], np.uint8)
    assert demo.grip(True, 0.01) and demo.data.eq_active[eq]  # thumb opposes the index
    touching["c"] = np.array([0, 1, 1, 0, 0], np.uint8)  # the thumb slides off
    steps = int(THUMB_GRACE_S / 0.01)
    assert all(demo.grip(True, 0.01) for _ in range(steps - 1))  # within the grace period it holds
    for _ in range(3):
        demo.grip(True, 0.01)
    assert not demo.data.eq_active[eq] and demo.slipped
    touching["c"] = np.array([1, 1, 1, 0, 0], np.uint8)
    assert not demo.grip(True, 0.01)  # a slipped grasp does not re-engage
    demo2 = _ball_demo()
    monkeypatch.setattr(demo2, "contacts", lambda: touching["c"].copy())
    touching["c"] = np.array([1, 1, 0, 0, 0], np.uint8)
    assert demo2.grip(True, 0.01)
    touching["c"] = np.array([0, 0, 0, 0, 0], np.uint8)  # letting go: the hand opens, the weld loosens
    assert all(demo2.grip(True, 0.01, opening=True) for _ in range(3 * steps)) and not demo2.slipped
    assert not demo2.grip(False) and not demo2.data.eq_active[demo2.hold_eq]


def test_a_failed_pick_is_drawn_again(tmp_path, monkeypatch):
    """synthesize retries a failed pick with a fresh draw of its script (attempt k seeds the script's
    generator), and writes the last attempt with its outcome when every attempt fails."""
    import dppipe.sim.synth as S

    seen = []
    real = S.run_plan

    def flaky(plan, resolution, render=True, seed=0, on_frame=None, attempt=0, videos=True):
        demo, rec, ok = real(plan, resolution, render=render, seed=seed, attempt=attempt, videos=videos)
        seen.append(attempt)
        return demo, rec, ok and attempt >= 1

    monkeypatch.setattr(S, "run_plan", flaky)
    ep = S.synthesize(tmp_path / "a", objects=["ball"], episodes=1, seed=1, resolution=(32, 18))[0]
    g = zarr.open_group(str(ep / "ground_truth.zarr"), mode="r")
    assert seen == [0, 1] and g.attrs["attempt"] == 1 and g.attrs["success"] is True
    seen.clear()

    def always_fails(plan, resolution, render=True, seed=0, on_frame=None, attempt=0, videos=True):
        demo, rec, _ = real(plan, resolution, render=render, seed=seed, attempt=attempt, videos=videos)
        seen.append(attempt)
        return demo, rec, False

    monkeypatch.setattr(S, "run_plan", always_fails)
    ep = S.synthesize(tmp_path / "b", objects=["ball"], episodes=1, seed=1, resolution=(32, 18), attempts=2)[0]
    g = zarr.open_group(str(ep / "ground_truth.zarr"), mode="r")
    assert seen == [0, 1] and g.attrs["attempt"] == 1 and g.attrs["success"] is False
    with pytest.raises(Exception, match="attempts"):
        S.synthesize(tmp_path / "c", objects=["ball"], episodes=1, attempts=0)
