"""Shared by the bench scripts: the JSON-line format of DESIGN.md and the machine description."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def machine() -> str:
    gpu = "none"
    try:
        import torch

        if torch.cuda.is_available():
            gpu = torch.cuda.get_device_name(0)
    except Exception:
        pass
    return f"{os.cpu_count()} cpu, gpu {gpu}"


def figure(name: str, value: float, unit: str, goal: str, **settings) -> None:
    """Print one figure as one JSON line on stdout, with the machine's load when it was measured."""
    try:
        settings.setdefault("load_average_1m", round(os.getloadavg()[0], 2))
    except OSError:  # pragma: no cover - no /proc/loadavg
        pass
    print(json.dumps({"figure": name, "value": value, "unit": unit, "goal": goal, "machine": machine(),
                      "settings": settings}), flush=True)


def note(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def parser(doc: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=doc)
    p.add_argument("--quick", action="store_true", help="a smaller run that still prints every figure")
    return p
