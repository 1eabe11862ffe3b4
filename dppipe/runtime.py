"""Environment defaults every dppipe process wants (the CLI and the tests set them the same way)."""

from __future__ import annotations

import os

DEFAULTS = {
    "MUJOCO_GL": "egl",  # offscreen rendering without a display
    "PYOPENGL_PLATFORM": "egl",
    "HF_HUB_OFFLINE": "1",  # weights come from local folders only, never from a hub at run time
    "TRANSFORMERS_OFFLINE": "1",
    "GLOG_minloglevel": "2",  # LiteRT under mediapipe stays quiet unless asked
    "TF_CPP_MIN_LOG_LEVEL": "2",
}


def set_defaults() -> None:
    """Set each default unless the user set the variable already."""
    for key, value in DEFAULTS.items():
        os.environ.setdefault(key, value)
