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


THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM")


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def threads_per_worker(workers: int) -> int:
    """Intra-op threads for each of `workers` processes sharing this machine's cores."""
    return max(1, usable_cores() // max(1, workers))


def limit_threads(n: int) -> dict[str, str]:
    """Cap the numeric libraries' thread pools at `n` in this process, unless the user set them.

    Called in a worker before any heavy import: torch, OpenBLAS and OpenCV read these variables when they
    load. N workers each spinning up one thread per core oversubscribe the machine (on two busy cores two
    torch threads ran 5-30x slower than one). Returns the values in force."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, str(n))
    return {var: os.environ[var] for var in THREAD_VARS}
