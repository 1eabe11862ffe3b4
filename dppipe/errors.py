"""One base error. The CLI turns a DppipeError into a one-line message and exit code 1."""

from __future__ import annotations


class DppipeError(Exception):
    """An error the user can act on: it says what was expected and what exists."""


class ConfigError(DppipeError):
    """A manifest, params block or sidecar is malformed."""


class StoreError(DppipeError):
    """The store is missing something or holds something corrupt."""


class StageError(DppipeError):
    """A stage could not do its job on one episode (recorded as a failure, the others go on)."""


class SchemaError(StageError):
    """A stage wrote outputs that do not match the schema it declared."""


class MissingPackage(DppipeError):
    """An optional package is needed for a backend."""


def require_package(module: str, purpose: str, pip_name: str | None = None):
    """Import `module` or raise an error that names what to install."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingPackage(
            f"{purpose} needs the Python package '{pip_name or module}': pip install {pip_name or module}"
        ) from exc
