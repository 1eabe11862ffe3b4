"""Detections the fit's norm check rejects: counted, and named in one warning per episode, never dropped
silently; and the mono fit that a wrong focal length no longer pushes past that check."""

import numpy as np

from dppipe.vision import hands as H
from stages.hand_track import Params
from tests.test_hand_fit import K, project, true_sequence


def candidates(J, uv):
    return [[H.Candidate(uv[t], J[t] - J[t].mean(0), 0.9, "Right")] for t in range(len(J))]


def test_a_wrong_focal_length_no_longer_rejects_a_mono_hand():
    """Landmarks of a known hand seen with fx = 500 px, fitted as mono video whose sidecar says fx = 60: with
    the bone-direction term (MediaPipe's 3D against the pixels) the norm check rejected every frame; the stage's
    mono defaults fit them all."""
    _, _, J = true_sequence(T=12)
    uv = project(J, K)
    wrong = K.copy()
    wrong[0, 0] = wrong[1, 1] = 60.0
    old = H.track_from_candidates(candidates(J, uv), wrong, weights=Params(w_bone_dir_mono=1.0).weights(False),
                                  mirror_margin=0.3).fit  # fmt: skip
    assert old.rejected.all() and not old.valid.any()
    assert (old.norm_error > 0.35).all()
    new = H.track_from_candidates(candidates(J, uv), wrong, weights=Params().weights(False), mirror_margin=0.3).fit
    assert new.valid.all() and not new.rejected.any()
    assert np.nanmax(new.norm_error) < 0.35 and np.median(new.norm_error) < 0.15


def test_rejected_detections_are_counted_and_named_in_one_warning(tmp_path, monkeypatch, capsys):
    """Three frames whose landmarks no hand of the sequence's shape can reach (fingertips flung out to four
    times their reach) are rejected by the norm check: the stage's metrics count them, and one stderr line
    names the episode's file, the count, the median error and the focal length to check."""
    from dppipe.run import run_stage
    from dppipe.store import Store
    from dppipe.testing import ingest_folder, make_episode

    n = 12
    make_episode(tmp_path / "eps", n_frames=n, size=(64, 48))  # mono, fx = 0.8 x width
    Kep = np.array([[51.2, 0, 32.0], [0, 51.2, 24.0], [0, 0, 1.0]])
    _, _, J = true_sequence(T=n)
    uv = project(J, Kep)
    bad = [4, 5, 6]
    for t in bad:
        for tip in (8, 12, 16, 20):
            uv[t, tip] = uv[t, 0] + 4.0 * (uv[t, tip] - uv[t, 0])

    def fake_detect(frames, n_frames, fps, model_path, num_hands=1, progress=None, what="left", refine_tips=False):
        for _ in frames:  # the stage decodes the video as it would for MediaPipe
            pass
        return candidates(J, uv)[:n_frames]

    monkeypatch.setattr(H, "detect_video", fake_detect)
    model = tmp_path / "stand_in.task"
    model.write_bytes(b"not a model: detect_video is replaced")
    store = Store(tmp_path / "store")
    src = ingest_folder(store, tmp_path / "eps")["ep0"]
    key = run_stage(store, "hand_track", {"model": str(model)}, inputs={"source": src}, episode="ep0")
    art = store.open("hand_track", key)
    valid = art.array("valid")
    assert not valid[bad].any() and valid[[t for t in range(n) if t not in bad]].all()
    m = art.manifest.metrics
    assert m["rejected_frames"] == 3 and m["rejected_norm_error_median"] > 0.35
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "hand_track: warning" in ln]
    assert len(lines) == 1
    line = lines[0]
    assert "ep0.mp4: 3 of 12 detected frames rejected: reprojection error above 0.35 palm lengths" in line
    assert f"(median {m['rejected_norm_error_median']:.2f})" in line and "fx = 51 px (0.80 image widths)" in line
    assert art.attrs["warnings"] == [line.split("hand_track: warning: ", 1)[1]]


def test_no_warning_without_rejections():
    from stages.hand_track import rejection_note

    _, _, J = true_sequence(T=6)
    fit = H.track_from_candidates(candidates(J, project(J, K)), K, weights=Params().weights(False)).fit
    assert fit.valid.all() and rejection_note(fit, "clip.mp4", K, (640, 360), False, False, 0.35) is None
