import os
import sys
from pathlib import Path

from dppipe.runtime import set_defaults  # noqa: E402

set_defaults()
# one intra-op thread per test process (torch reads this when first imported): on two busy cores, two
# torch threads spin against each other and tiny models gain nothing from more
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = ROOT.parent / "shared" / "data"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.exists():
        pytest.skip(f"real data folder {SHARED_DATA} is absent (it sits beside the checkout in CI)")
    return SHARED_DATA
