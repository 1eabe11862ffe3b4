"""A restricted unpickler for pickles that come from outside (VITRA annotations, MANO files).

Only numpy arrays, numpy scalars/dtypes and plain Python containers are admitted. Classes that files
commonly carry but we do not want (chumpy arrays in MANO files, scipy sparse matrices) can be replaced
by a caller-provided factory that turns their pickled state into a numpy array.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any, Callable

from dppipe.errors import ConfigError

_ALLOWED = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("builtins", "slice"),
    ("builtins", "complex"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("collections", "OrderedDict"),
    ("_codecs", "encode"),
}


class _Restricted(pickle.Unpickler):
    def __init__(self, file, replace: dict[tuple[str, str], Callable[..., Any]], where: str):
        super().__init__(file, encoding="latin1")
        self._replace = replace
        self._where = where

    def find_class(self, module: str, name: str):
        if module == "__builtin__":  # Python 2 pickles (MANO's release files) name builtins this way
            module = "builtins"
        if (module, name) in self._replace:
            return self._replace[(module, name)]
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise ConfigError(
            f"{self._where}: the pickle asks for '{module}.{name}', which is not admitted "
            "(only numpy arrays and plain containers are loaded from outside pickles)"
        )


def safe_load(
    source: str | Path | bytes,
    replace: dict[tuple[str, str], Callable[..., Any]] | None = None,
) -> Any:
    """Unpickle `source` (a path or bytes) admitting only numpy types and plain containers.

    A `.npy` file holding a pickled object (what `np.save(allow_pickle=True)` writes for a dict) is read
    too: its header is parsed and the pickle after it is loaded with the same restrictions.
    """
    where = str(source) if not isinstance(source, bytes) else "<bytes>"
    if isinstance(source, bytes):
        data = source
    else:
        try:
            data = Path(source).read_bytes()
        except OSError as exc:
            raise ConfigError(f"{where}: cannot read: {exc}") from exc
    buf = io.BytesIO(data)
    if data[:6] == b"\x93NUMPY":
        import numpy.lib.format as fmt

        version = fmt.read_magic(buf)
        if version == (1, 0):
            shape, _fortran, dtype = fmt.read_array_header_1_0(buf)
        else:
            shape, _fortran, dtype = fmt.read_array_header_2_0(buf)
        if dtype.hasobject:
            obj = _Restricted(buf, replace or {}, where).load()
            # np.save of a dict writes a 0-d object array: hand back the dict itself
            if getattr(obj, "shape", None) == () and getattr(obj, "dtype", None) == object:
                obj = obj.item()
            return obj
        buf.seek(0)
        import numpy as np

        return np.load(buf, allow_pickle=False)
    try:
        return _Restricted(buf, replace or {}, where).load()
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"{where}: not a readable pickle: {exc}") from exc
