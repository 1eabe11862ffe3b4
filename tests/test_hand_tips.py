"""Fingertip refinement: the detector's tip inside the fingertip moves to where the finger's skin ends."""

import numpy as np

from dppipe.vision import hands as H

SKIN = (224, 172, 150)
TABLE = (70, 55, 40)


def finger_image(end=(150.0, 60.0), width=14, bg=TABLE):
    """A 240x160 image with one horizontal finger from x=40 to `end` (a rounded end), on `bg`."""
    import cv2

    img = np.zeros((160, 240, 3), np.uint8)
    img[:] = bg
    # a capsule: the skin ends at end[0]; the cap's centre lies one radius inside
    r = width // 2
    cv2.line(img, (40, int(end[1])), (int(end[0]) - r, int(end[1])), SKIN, width)
    cv2.circle(img, (int(end[0]) - r, int(end[1])), r, SKIN, -1)
    return img


def landmarks(tip_x=140.0, y=60.0):
    """21 landmarks: the index finger along the row y with its tip at tip_x; the others far away."""
    uv = np.tile(np.array([[20.0, 140.0]]), (21, 1))
    uv[5], uv[6], uv[7], uv[8] = [60, y], [90, y], [115, y], [tip_x, y]
    for t in (4, 12, 16, 20):  # the other digits: too short in the image to refine (pointing at the camera)
        uv[t] = uv[t - 1] + [1.0, 0.0]
    return uv


def test_tip_moves_to_the_end_of_the_skin():
    img = finger_image(end=(150.0, 60.0))
    uv = landmarks(tip_x=140.0)
    out, ext = H.refine_tips(img, uv)
    assert abs(out[8, 0] - 150.0) <= 1.5 and abs(out[8, 1] - 60.0) < 1e-6
    assert ext[1] > 8.0
    # nothing else moves; digits too short in the image are left alone
    keep = [j for j in range(21) if j != 8]
    np.testing.assert_array_equal(out[keep], uv[keep])
    assert (ext[[0, 2, 3, 4]] == 0).all()


def test_tip_without_an_edge_nearby_is_left_alone():
    # the finger lies in front of skin-coloured background: no end within the search, so no change
    img = finger_image(end=(150.0, 60.0), bg=SKIN)
    uv = landmarks(tip_x=140.0)
    out, ext = H.refine_tips(img, uv)
    np.testing.assert_array_equal(out, uv)
    assert (ext == 0).all()


def test_tip_already_off_the_finger_is_left_alone():
    img = finger_image(end=(150.0, 60.0))
    uv = landmarks(tip_x=156.0)  # the detector's tip is beyond the skin, on the table
    out, _ = H.refine_tips(img, uv)
    np.testing.assert_array_equal(out, uv)


def test_missing_landmarks_pass_through():
    img = finger_image()
    uv = np.full((21, 2), np.nan)
    out, ext = H.refine_tips(img, uv)
    assert np.isnan(out).all() and (ext == 0).all()


def test_synthesized_hand_skin_is_wound_outwards():
    """The human hand's skin (what the synthesizer films) is wound with its faces outwards. Turned inside
    out, the renderer culls the near side and draws the far one: the camera sees the palm through the back
    of the hand, and the rendered depth and stereo lie 20-40 mm behind the joints."""
    import re

    from dppipe.sim.human import ASSET

    xml = ASSET.read_text()
    v = np.array(re.search(r'<skin [^>]*vertex="([^"]+)"', xml).group(1).split(), float).reshape(-1, 3)
    f = np.array(re.search(r'<skin [^>]*face="([^"]+)"', xml).group(1).split(), int).reshape(-1, 3)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6  # > 0 when the normals point outwards
    assert 3e-4 < volume < 2e-3  # a hand and 17 cm of forearm: 0.3-2 litres
