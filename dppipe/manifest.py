"""Manifests: pydantic models, canonical JSON and content keys.

Every model is frozen and forbids unknown keys, so a typo is an error naming the key and the valid ones.
A key is the sha256 of the canonical JSON of a `KeySpec`:

    json.dumps(spec.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))

Nothing that varies between machines or runs (paths, timestamps, hosts, worker counts) enters a key.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dppipe.errors import ConfigError

SCHEME = "dppipe/1"
"""The key scheme. Bump it when the way keys are computed changes."""

M = TypeVar("M", bound=BaseModel)


class Frozen(BaseModel):
    """Base of every manifest model: immutable, no unknown keys."""

    # non-finite numbers (NaN, inf, 1e999) are refused at the door: JSON would store them as null
    model_config = ConfigDict(frozen=True, extra="forbid", protected_namespaces=(), allow_inf_nan=False)


def _valid_keys(cls: type[BaseModel], loc: tuple) -> list[str]:
    """The field names valid at `loc` (a pydantic error location) inside `cls`."""
    target: Any = cls
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        fields = getattr(target, "model_fields", None)
        if not fields or part not in fields:
            return []
        ann = fields[part].annotation
        target = _model_in(ann)
        if target is None:
            return []
    fields = getattr(target, "model_fields", None)
    return sorted(fields) if fields else []


def _model_in(ann: Any) -> type[BaseModel] | None:
    import typing

    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    for arg in typing.get_args(ann):
        found = _model_in(arg)
        if found is not None:
            return found
    return None


def format_validation_error(cls: type[BaseModel], exc: ValidationError, where: str) -> str:
    """One readable message for a pydantic error: unknown keys name the valid ones."""
    lines = []
    for err in exc.errors():
        loc = tuple(err["loc"])
        dotted = ".".join(str(p) for p in loc) or "(top level)"
        if err["type"] == "extra_forbidden":
            valid = _valid_keys(cls, loc)
            lines.append(f"unknown key '{dotted}'; valid keys: {', '.join(valid)}")
        elif err["type"] == "missing":
            lines.append(f"missing key '{dotted}'")
        else:
            lines.append(f"'{dotted}': {err['msg']} (got {err.get('input')!r})")
    return f"{where}: " + "; ".join(lines)


def parse(cls: type[M], data: Any, where: str) -> M:
    """Validate `data` as `cls`, turning a pydantic error into a ConfigError that names `where`."""
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(cls, exc, where)) from None


YAML_MAX_NODES = 1_000_000  # nodes of a document with its aliases expanded (an alias bomb has billions)


def _expanded_nodes(node, memo: dict) -> int:
    """Nodes in `node` with every alias expanded, counted without expanding (shared nodes once each)."""
    k = id(node)
    if k not in memo:
        if isinstance(node, yaml.SequenceNode):
            memo[k] = 1 + sum(_expanded_nodes(c, memo) for c in node.value)
        elif isinstance(node, yaml.MappingNode):
            memo[k] = 1 + sum(_expanded_nodes(a, memo) + _expanded_nodes(b, memo) for a, b in node.value)
        else:
            memo[k] = 1
    return memo[k]


def _one_line(text: str, limit: int = 300) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


def load_yaml(path: str | Path) -> Any:
    """A YAML file's one document (safe types only). Aliases are allowed as long as the document they
    expand to stays under YAML_MAX_NODES nodes; errors are one line naming the file."""
    path = Path(path)
    try:
        loader = yaml.SafeLoader(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read ({_one_line(exc)})") from None
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        n = _expanded_nodes(node, {})
        if n > YAML_MAX_NODES:
            raise ConfigError(f"{path}: its aliases expand to {n:,} nodes (at most {YAML_MAX_NODES:,}); "
                              "not loaded")
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {_one_line(exc)}") from None
    finally:
        loader.dispose()


def load_json(path: str | Path) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid JSON: {exc}") from exc


# --- canonical JSON and keys -------------------------------------------------------------------------


def canonical_json(obj: Any) -> str:
    """The one serialisation keys are computed from."""
    if isinstance(obj, BaseModel):
        obj = obj.model_dump(mode="json")
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def sha256_hex(data: bytes | str) -> str:
    if isinstance(data, str):
        data = data.encode()
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


class Backend(Frozen):
    """A learned component: its name and the digest of its weights (none for classical code)."""

    name: str = Field(description="Backend name, e.g. 'mediapipe', 'stereo', 'sam3'.")
    digest: str | None = Field(default=None, description="sha256 of the weights the backend loaded.")


InputRef = str | list[str]


class KeySpec(Frozen):
    """What a key is computed from, and nothing else."""

    scheme: str = SCHEME
    stage: str
    version: str
    params: dict[str, Any] = Field(default_factory=dict)
    inputs: dict[str, InputRef] = Field(default_factory=dict, description="slot -> upstream key(s)")
    backend: Backend | None = None

    @property
    def key(self) -> str:
        return sha256_hex(canonical_json(self))


# --- artifact manifests ------------------------------------------------------------------------------


class ArrayInfo(Frozen):
    shape: tuple[int, ...]
    dtype: str
    checksum: str = Field(description="'<algo>:<hex>' over the array's C-order bytes")


class ArtifactManifest(Frozen):
    """`manifest.json` of one artifact, written last: an artifact without it does not exist."""

    key: str
    spec: KeySpec
    episode: str | None = Field(default=None, description="Episode name (display only, not in the key).")
    arrays: dict[str, ArrayInfo] = Field(default_factory=dict)
    files: dict[str, str] = Field(default_factory=dict, description="file name -> sha256 of its bytes")
    attrs: dict[str, Any] = Field(default_factory=dict, description="Small JSON outputs of the stage.")
    metrics: dict[str, Any] = Field(default_factory=dict)
    started: str | None = None
    ended: str | None = None
    host: str | None = None
    cpu: str | None = Field(default=None, description="The processor it was computed on (model; vector extension; "
                            "cpus): float results of the same key can differ in their last bits between processors.")
    packages: dict[str, str] = Field(default_factory=dict)
    code_fingerprint: str | None = Field(default=None, description="sha256 of the stage module's source.")
    derived: dict[str, Any] = Field(default_factory=dict, description="Provenance notes, e.g. manual labels.")
    checksum: str | None = Field(
        default=None, description="sha256 of this manifest's canonical JSON without this field: `verify` finds an "
        "edit to any of it (attrs carry calibration). None in artifacts written before it existed."
    )

    def content_checksum(self) -> str:
        return sha256_hex(canonical_json(self.model_dump(mode="json", exclude={"checksum"})))

    def sealed(self) -> "ArtifactManifest":
        """A copy carrying its own checksum."""
        return self.model_copy(update={"checksum": self.content_checksum()})


# --- pipelines ---------------------------------------------------------------------------------------


class Step(Frozen):
    """One stage call in a pipeline."""

    stage: str = Field(description="A registered stage name.")
    id: str | None = Field(default=None, description="Step id; defaults to the stage name.")
    params: dict[str, Any] = Field(default_factory=dict, description="The stage's Params, validated.")
    inputs: dict[str, str | None] = Field(
        default_factory=dict,
        description="slot -> step id, overriding the slot's default upstream step; null leaves an optional slot empty.",
    )
    ref: str | None = Field(default=None, description="Name a ref to this step's output (set stages).")
    sources: str | None = Field(
        default=None, description="Source stages only: which of the pipeline's `sources` folders to read."
    )
    prefer_ref: str | None = Field(
        default=None,
        description=(
            "Per-episode steps: a ref pattern with '{episode}' (e.g. 'contacts/{episode}'). Where that ref "
            "names an artifact of this stage made from the same inputs (a person's reviewed labels), it "
            "stands in for this step's output for that episode."
        ),
    )

    @property
    def step_id(self) -> str:
        return self.id or self.stage


class SynthSpec(Frozen):
    """Episodes the simulated world films when a source folder does not exist yet (`dppipe synth`)."""

    task: str = Field("pick-place", description="Task name in the sim registry.")
    objects: list[str] = Field(default_factory=lambda: ["bottle", "box", "ball", "towel", "teddy"])
    episodes: int = Field(4, ge=1, description="Episodes in all (objects are cycled).")
    seed: int = 0
    diverse: bool = Field(False, description="A pretraining corpus of many shapes and tasks.")
    resolution: tuple[int, int] = (640, 360)


class Pipeline(Frozen):
    """A pipeline manifest (YAML under manifests/)."""

    name: str
    sources: str | dict[str, str] | None = Field(
        default=None, description="Folder of episodes (or name -> folder), relative to the manifest."
    )
    store: str | None = Field(default=None, description="Store root or fsspec URL; default ./cache.")
    synth: dict[str, SynthSpec] = Field(
        default_factory=dict, description="source name -> episodes to synthesize into it if it is missing."
    )
    steps: list[Step]
    kind: Literal["pipeline"] = "pipeline"

    def step(self, step_id: str) -> Step:
        for s in self.steps:
            if s.step_id == step_id:
                return s
        raise ConfigError(
            f"pipeline '{self.name}' has no step '{step_id}'; steps: {', '.join(s.step_id for s in self.steps)}"
        )


def resolve_sources(pipe: Pipeline, base: Path, override: str | Path | dict | None = None) -> dict[str, Path]:
    """name -> folder of episodes. A manifest's single folder is named 'default'. A single folder given
    as `override` replaces the manifest's 'task' source if it has one (else 'default'); the others stay."""
    raw = pipe.sources
    if raw is None:
        raw = {}
    elif isinstance(raw, (str, Path)):
        raw = {"default": str(raw)}
    out = {k: (base / v if not Path(v).is_absolute() else Path(v)) for k, v in raw.items()}
    if isinstance(override, dict):
        out.update({k: Path(v) for k, v in override.items()})
    elif override is not None:
        out["task" if "task" in out else "default"] = Path(override)
    return out


def load_pipeline(path: str | Path) -> tuple[Pipeline, Path]:
    """Load a pipeline YAML; returns the model and the folder relative paths resolve against."""
    path = Path(path)
    pipe = parse(Pipeline, load_yaml(path), str(path))
    ids = [s.step_id for s in pipe.steps]
    dup = {i for i in ids if ids.count(i) > 1}
    if dup:
        raise ConfigError(f"{path}: duplicate step ids {sorted(dup)}; give each an 'id'")
    return pipe, path.parent.resolve()
