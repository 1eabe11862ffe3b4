"""The grasp-window keypoint error, as bench/hands.py computes it: on a synthetic sequence whose error is
known, only inside the window."""

from __future__ import annotations

import numpy as np

from dppipe.vision import handmodel as hm


def test_grasp_window_spans_each_onset():
    c = np.zeros((80, 5), np.uint8)
    c[30:50, 1] = 1  # one grasp from frame 30 (thumb first) ...
    c[32:50, 2] = 1
    c[70:75, 0] = 1  # ... and another at 70
    w = hm.grasp_window(c)
    assert np.nonzero(w)[0].tolist() == list(range(20, 46)) + list(range(60, 80))
    assert not hm.grasp_window(np.zeros((10, 5))).any()
    assert hm.grasp_window(np.ones((10, 5)), (-2, 3))[:4].tolist() == [True] * 4  # an onset at frame 0


def test_kp6_grasp_error_sees_the_offset_only_in_the_window():
    rng = np.random.default_rng(0)
    T = 120
    truth = rng.normal(0, 0.05, (T, 6, 3))
    contacts = np.zeros((T, 5), np.uint8)
    contacts[60:90, :2] = 1
    window = hm.grasp_window(contacts)
    pred = truth.copy()
    off = np.array([0.0, 0.040, 0.0, 0.0, 0.0, 0.0])  # the thumb 40 mm off, in the grasp window only
    pred[window, :, 0] += off
    pred[~window] += 0.002  # 2 mm everywhere else (3.46 mm: all three axes)
    valid = np.ones(T, bool)
    valid[55] = False  # an invalid frame inside the window does not count
    pred[55] = 9.0
    g = hm.kp6_errors_mm(pred, truth, valid, window)
    assert g.shape == (window.sum() - 1, 6)
    assert np.allclose(np.median(g, axis=0), 1000 * off)
    allf = hm.kp6_errors_mm(pred, truth, valid)
    assert abs(np.median(allf[:, 1]) - 2 * np.sqrt(3)) < 1e-6  # the all-frames median hides the grasp's thumb
