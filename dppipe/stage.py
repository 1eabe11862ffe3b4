"""The Stage contract and its registry.

A stage declares, without running: its name and explicit version, a pydantic `Params`, its input slots
(each with the step it reads by default), whether it maps over episodes or runs once over a set, and the
schema of its outputs. The runner checks every run's outputs against that schema before committing.

A stage's `run(ctx)` gets read-only input artifacts and returns an `Outputs`; it never learns which
executor runs it, where the store is, or how many workers there are.
"""

from __future__ import annotations

import abc
import dataclasses
import hashlib
import importlib
import inspect
import sys
from typing import Any, Callable, ClassVar, Literal

import numpy as np

from dppipe.errors import ConfigError, SchemaError
from dppipe.manifest import Backend, Frozen, parse

Dim = int | str
"""An array dimension: a fixed size, or a symbol ('T', 'N', ...) that must agree across arrays."""


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    dtype: str
    dims: tuple[Dim, ...]
    optional: bool = False
    compress: bool = True
    doc: str = ""


@dataclasses.dataclass(frozen=True)
class Slot:
    """An input slot. `default` is the step id read when the pipeline names none."""

    default: str
    many: bool = False  # a set stage reads every episode's artifact of that step
    optional: bool = False
    doc: str = ""


@dataclasses.dataclass
class Outputs:
    """What a stage returns: arrays (checked against the schema), small JSON attrs, files, metrics."""

    arrays: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    attrs: dict[str, Any] = dataclasses.field(default_factory=dict)
    files: dict[str, bytes | str] = dataclasses.field(default_factory=dict)  # name -> bytes or local path
    metrics: dict[str, Any] = dataclasses.field(default_factory=dict)
    derived: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Context:
    """What `Stage.run` sees."""

    params: Frozen
    inputs: dict[str, Any]  # slot -> Artifact, or list[Artifact] for a `many` slot, or None if optional
    episode: str | None
    key: str
    progress: Callable[[float, str], None] = lambda frac, msg="": None
    scratch: str | None = None  # a private local folder for temporary files, removed after the run
    source: Any = None  # for source stages: the episode's discovered files (see stages/ingest.py)


class Stage(abc.ABC):
    """Base class. Subclasses set the class attributes and implement `outputs` and `run`."""

    name: ClassVar[str]
    version: ClassVar[str]
    Params: ClassVar[type[Frozen]]
    slots: ClassVar[dict[str, Slot]] = {}
    mode: ClassVar[Literal["episode", "set", "source"]] = "episode"
    doc: ClassVar[str] = ""

    # --- declared without running -------------------------------------------------------------------
    @abc.abstractmethod
    def outputs(self, params: Frozen) -> dict[str, ArraySpec]:
        """The output schema for these params, declared without running."""

    def backend(self, params: Frozen) -> Backend | None:
        """The learned component this run uses (its weights' digest enters the key)."""
        return None

    def refuses(self, params: Frozen, layout: str, fields: frozenset[str] = frozenset()) -> str | None:
        """Why these params cannot serve an episode of this sidecar layout, whose sidecar sets `fields`
        (None: they can). The planner asks before anything runs, so a wrong backend fails the plan, not a
        run halfway through."""
        return None

    def parse_params(self, raw: dict[str, Any] | Frozen | None, where: str = "") -> Frozen:
        if isinstance(raw, self.Params):
            return raw
        return parse(self.Params, raw or {}, where or f"params of stage '{self.name}'")

    # --- the work -----------------------------------------------------------------------------------
    @abc.abstractmethod
    def run(self, ctx: Context) -> Outputs:
        """Do the stage's work on one episode (or the set) and return its outputs."""

    # --- code fingerprint, for `status` ---------------------------------------------------------------
    @classmethod
    def fingerprint(cls) -> str:
        module = sys.modules[cls.__module__]
        try:
            src = inspect.getsource(module)
        except (OSError, TypeError):
            src = cls.__qualname__
        return hashlib.sha256(src.encode()).hexdigest()


# --- schema checking ---------------------------------------------------------------------------------


def check_outputs(stage: Stage, params: Frozen, out: Outputs) -> None:
    """Raise SchemaError unless `out.arrays` matches the declared schema exactly."""
    schema = stage.outputs(params)
    problems = []
    extra = sorted(set(out.arrays) - set(schema))
    if extra:
        problems.append(f"undeclared arrays {extra}")
    symbols: dict[str, tuple[int, str]] = {}
    for name, spec in schema.items():
        if name not in out.arrays:
            if not spec.optional:
                problems.append(f"missing array '{name}'")
            continue
        arr = out.arrays[name]
        if not isinstance(arr, np.ndarray):
            problems.append(f"'{name}' is {type(arr).__name__}, not a numpy array")
            continue
        if np.dtype(arr.dtype) != np.dtype(spec.dtype):
            problems.append(f"'{name}' has dtype {arr.dtype}, declared {spec.dtype}")
        if arr.ndim != len(spec.dims):
            problems.append(f"'{name}' has shape {arr.shape}, declared dims {spec.dims}")
            continue
        for size, dim in zip(arr.shape, spec.dims):
            if isinstance(dim, int):
                if size != dim:
                    problems.append(f"'{name}' has shape {arr.shape}, declared dims {spec.dims}")
                    break
            else:
                seen = symbols.setdefault(dim, (size, name))
                if seen[0] != size:
                    problems.append(f"dim '{dim}' is {seen[0]} in '{seen[1]}' but {size} in '{name}'")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all() and "nan" not in spec.doc.lower():
            problems.append(f"'{name}' holds NaN or inf (declare 'NaN' in its doc if that is meant)")
    if problems:
        raise SchemaError(f"stage '{stage.name}' wrote outputs that break its schema: " + "; ".join(problems))


# --- the registry ------------------------------------------------------------------------------------

_REGISTRY: dict[str, Stage] = {}
_BUILTIN_MODULES = (
    "stages.ingest",
    "stages.segment",
    "stages.depth_lift",
    "stages.hand_track",
    "stages.contact_annotate",
    "stages.tokenize",
    "stages.train",
    "stages.ik_retarget",
    "stages.deploy",
)


def register(cls: type[Stage]) -> type[Stage]:
    """Class decorator. A second stage with the same name is refused."""
    for attr in ("name", "version", "Params"):
        if not hasattr(cls, attr):
            raise ConfigError(f"stage class {cls.__qualname__} lacks '{attr}'")
    existing = _REGISTRY.get(cls.name)
    if existing is not None and (type(existing).__module__, type(existing).__qualname__) != (
        cls.__module__,
        cls.__qualname__,
    ):
        raise ConfigError(
            f"a stage named '{cls.name}' is already registered ({type(existing).__module__}."
            f"{type(existing).__qualname__}); pick another name"
        )
    _REGISTRY[cls.name] = cls()
    return cls


def unregister(name: str) -> None:
    """Remove a stage (tests register their own and clean up)."""
    _REGISTRY.pop(name, None)


def load_builtin_stages() -> None:
    """Import the built-in stage modules, and any listed in $DPPIPE_PLUGINS (comma-separated modules)."""
    import os

    plugins = tuple(m.strip() for m in os.environ.get("DPPIPE_PLUGINS", "").split(",") if m.strip())
    for mod in plugins:
        importlib.import_module(mod)
    for mod in _BUILTIN_MODULES:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:  # a real import error inside the stage module
                raise


def get_stage(name: str) -> Stage:
    load_builtin_stages()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ConfigError(f"no stage named '{name}'; registered stages: {', '.join(sorted(_REGISTRY))}") from None


def registered_modules() -> list[str]:
    """The modules the registered stages come from (so worker processes can import the same)."""
    return sorted({type(s).__module__ for s in _REGISTRY.values()})


def all_stages() -> dict[str, Stage]:
    load_builtin_stages()
    return dict(_REGISTRY)
