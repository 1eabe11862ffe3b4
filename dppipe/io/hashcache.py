"""sha256 of files, remembered by (path, size, mtime, inode) so a no-op rerun does not reread videos.

The cache is a speed-up only: keys are always the sha256 of the bytes.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

from dppipe.manifest import sha256_file


class HashCache:
    def __init__(self, path: str | Path | None):
        self.path = Path(path) if path else None
        self._data: dict[str, list] = {}
        self._dirty = False
        if self.path and self.path.exists():
            try:
                self._data = json.loads(self.path.read_text())
            except (OSError, ValueError):
                self._data = {}

    def digest(self, path: str | Path) -> str:
        p = os.path.abspath(path)
        st = os.stat(p)
        stamp = [st.st_size, st.st_mtime_ns, st.st_ino]
        hit = self._data.get(p)
        if hit and hit[:3] == stamp:
            return hit[3]
        h = sha256_file(p)
        self._data[p] = [*stamp, h]
        self._dirty = True
        return h

    def save(self) -> None:
        if not (self.path and self._dirty):
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex}")
        tmp.write_text(json.dumps(self._data))
        os.replace(tmp, self.path)
        self._dirty = False
