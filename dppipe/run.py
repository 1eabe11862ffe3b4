"""The planner (what runs and why) and the executors (inline, process pool; Ray later).

`plan()` computes every key before anything runs. `Runner.run()` executes the plan step by step; within a
step, episodes go to the executor in parallel. Every decision is an `Event` (HIT, MISS, RUN, FAIL, SKIP)
that the CLI prints and tests assert on. One episode failing never stops the others: its failure is
recorded under `<store>/failures/` and the run ends with a non-zero exit code; a rerun retries it.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import fcntl
import shutil
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Literal

from dppipe.errors import ConfigError, DppipeError, StoreError
from dppipe.manifest import KeySpec, Pipeline, Step
from dppipe.stage import Context, Outputs, Stage, check_outputs, get_stage
from dppipe.store import Store, is_disk_full

EventKind = Literal["HIT", "MISS", "RUN", "FAIL", "SKIP"]


@dataclasses.dataclass(frozen=True)
class Event:
    kind: EventKind
    step: str
    stage: str
    episode: str | None
    key: str
    reason: str = ""
    seconds: float = 0.0

    def line(self) -> str:
        ep = f" {self.episode}" if self.episode else ""
        why = f" ({self.reason})" if self.reason else ""
        return f"{self.kind:<4} {self.step}{ep} {self.key[:12]}{why}"


@dataclasses.dataclass
class PlanItem:
    step: Step
    stage: Stage
    episode: str | None  # None for a set stage
    spec: KeySpec
    params: Any
    deps: list[tuple[str, str | None]]  # (step id, episode) this item reads
    input_stages: dict[str, str]  # slot -> stage name of the upstream artifact(s)
    source: Any = None
    slot_deps: dict[str, Any] = dataclasses.field(default_factory=dict)  # slot -> node | [node]
    set_episodes: list[str] = dataclasses.field(default_factory=list)
    many_slots: dict[str, str] = dataclasses.field(default_factory=dict)  # slot -> upstream step id
    cached: bool = False
    reason: str = ""
    key: str = ""  # computed once from `spec`

    def __post_init__(self):
        self.key = self.spec.key


@dataclasses.dataclass
class Plan:
    items: list[PlanItem]
    store: Store

    def by_step(self) -> dict[str, list[PlanItem]]:
        out: dict[str, list[PlanItem]] = {}
        for it in self.items:
            out.setdefault(it.step.step_id, []).append(it)
        return out


# --- planning ----------------------------------------------------------------------------------------


def _why(store: Store, item: PlanItem) -> str:
    fail = store.failure(item.stage.name, item.key)
    if fail is not None:
        return f"failed before: {fail.get('reason', '?')}"
    last = store.last_spec(item.step.step_id, item.episode or "_set")
    if last is None:
        return "new"
    if last.key == item.key:
        return "not in store (removed or corrupt)"
    if last.version != item.spec.version:
        return f"version bump {last.version} -> {item.spec.version}"
    if last.params != item.spec.params:
        changed = sorted(k for k in set(last.params) | set(item.spec.params) if last.params.get(k) != item.spec.params.get(k))
        return f"new params ({', '.join(changed)})"
    if last.backend != item.spec.backend:
        return "new backend weights"
    if last.inputs != item.spec.inputs:
        changed = sorted(k for k in set(last.inputs) | set(item.spec.inputs) if last.inputs.get(k) != item.spec.inputs.get(k))
        return f"new input ({', '.join(changed)})"
    return "scheme changed"


def _preferred(store: Store, step: Step, stage: str, episode: str, spec: KeySpec) -> KeySpec:
    """The spec of the artifact `step.prefer_ref` names for this episode, if it was made from the same
    inputs (for every slot the planned spec has); else the planned spec."""
    if not step.prefer_ref:
        return spec
    ref = store.get_ref(step.prefer_ref.format(episode=episode))
    if ref is None or ref[0] != stage or not store.exists(*ref):
        return spec
    other = store.manifest(*ref).spec
    if all(other.inputs.get(slot) == key for slot, key in spec.inputs.items()):
        return other
    return spec


def plan(
    pipeline: Pipeline,
    store: Store,
    sources: str | Path | dict[str, Path] | None = None,
    only: Iterable[str] | None = None,
) -> Plan:
    """Every (step, episode) with its key, cached or to run (and why). Nothing is run or read but
    manifests' existence, the episode index and file digests (cached by stat)."""
    from dppipe.io.hashcache import HashCache

    items: list[PlanItem] = []
    keys: dict[str, dict[str | None, PlanItem]] = {}  # step id -> episode -> item
    stage_of: dict[str, str] = {}
    layout_of: dict[str, str | None] = {}  # episode -> its sidecar's layout, for Stage.refuses
    fields_of: dict[str, frozenset[str]] = {}  # episode -> its sidecar's fields that are set, for Stage.refuses
    if sources is not None and not isinstance(sources, dict):
        sources = {"default": Path(sources)}
    sources = sources or {}
    hash_cache = HashCache(Path(store.root) / ".hashcache.json" if store.local else None)
    for step in pipeline.steps:
        try:
            stage = get_stage(step.stage)
        except ConfigError as exc:
            raise ConfigError(f"pipeline '{pipeline.name}', step '{step.step_id}': {exc}") from None
        params = stage.parse_params(step.params, f"pipeline '{pipeline.name}', step '{step.step_id}' params")
        pdict = params.model_dump(mode="json")
        backend = stage.backend(params)
        stage_of[step.step_id] = stage.name
        unknown = set(step.inputs) - set(stage.slots)
        if unknown:
            raise ConfigError(
                f"step '{step.step_id}' names inputs {sorted(unknown)}; stage '{stage.name}' has slots: "
                f"{', '.join(stage.slots) or 'none'}"
            )
        slot_steps: dict[str, str | None] = {}
        for slot, decl in stage.slots.items():
            up = step.inputs.get(slot, decl.default)
            if up is None:
                if not decl.optional:
                    raise ConfigError(f"step '{step.step_id}': slot '{slot}' of stage '{stage.name}' is not optional")
                slot_steps[slot] = None
                continue
            if up not in keys:
                if decl.optional and slot not in step.inputs:  # an optional default the pipeline lacks
                    slot_steps[slot] = None
                    continue
                raise ConfigError(
                    f"step '{step.step_id}' reads slot '{slot}' from step '{up}', which is not earlier in the "
                    f"pipeline; earlier steps: {', '.join(keys) or 'none'}"
                )
            slot_steps[slot] = up
        made: dict[str | None, PlanItem] = {}
        if stage.mode == "source":
            name = step.sources or ("default" if "default" in sources else next(iter(sources), None))
            if name not in sources:
                raise ConfigError(
                    f"step '{step.step_id}' ({stage.name}) reads episodes from sources '{name or 'default'}'; "
                    f"sources given: {', '.join(sources) or 'none'} (pass a folder of episodes)"
                )
            for ep in stage.discover(sources[name], hash_cache):  # type: ignore[attr-defined]
                layout_of[ep.name] = getattr(ep, "layout", None)
                fields_of[ep.name] = getattr(ep, "fields", frozenset())
                spec = KeySpec(stage=stage.name, version=stage.version, params=pdict, inputs={"content": ep.content}, backend=backend)
                made[ep.name] = PlanItem(step, stage, ep.name, spec, params, [], {}, source=ep)
        elif stage.mode == "episode":
            per_ep = [set(keys[up]) for up in slot_steps.values() if up is not None and None not in keys[up]]
            episodes = sorted(set.intersection(*per_ep)) if per_ep else []
            refused = [(ep, layout_of[ep], why) for ep in episodes if layout_of.get(ep)
                       for why in [stage.refuses(params, layout_of[ep], fields_of.get(ep, frozenset()))] if why]
            if refused:
                ep, layout, why = refused[0]
                more = f" (and {len(refused) - 1} more episodes)" if len(refused) > 1 else ""
                raise ConfigError(f"step '{step.step_id}' cannot run on episode '{ep}' (layout {layout}){more}: {why}")
            for ep in episodes:
                inputs, deps, in_stages, slot_deps = {}, [], {}, {}
                ok = True
                for slot, up in slot_steps.items():
                    if up is None:
                        continue
                    upstream = keys[up]
                    if None in upstream:  # a set step feeding per-episode ones (e.g. a policy)
                        inputs[slot] = upstream[None].key
                        deps.append((up, None))
                        slot_deps[slot] = (up, None)
                    elif ep in upstream:
                        inputs[slot] = upstream[ep].key
                        deps.append((up, ep))
                        slot_deps[slot] = (up, ep)
                    else:
                        ok = False
                    in_stages[slot] = stage_of[up]
                if ok:
                    spec = KeySpec(stage=stage.name, version=stage.version, params=pdict, inputs=inputs, backend=backend)
                    spec = _preferred(store, step, stage.name, ep, spec)
                    made[ep] = PlanItem(step, stage, ep, spec, params, deps, in_stages, slot_deps=slot_deps)
        else:  # set: `many` slots list the same episodes, in the same order (those every such slot has)
            inputs, deps, in_stages, slot_deps = {}, [], {}, {}
            many = {slot: up for slot, up in slot_steps.items() if up is not None and stage.slots[slot].many}
            per_ep = [set(keys[up]) - {None} for up in many.values()]
            set_eps = sorted(set.intersection(*per_ep)) if per_ep else []
            for slot, up in slot_steps.items():
                if up is None:
                    continue
                upstream = keys[up]
                in_stages[slot] = stage_of[up]
                if slot in many:
                    inputs[slot] = [upstream[e].key for e in set_eps]
                    deps.extend((up, e) for e in set_eps)
                    slot_deps[slot] = [(up, e) for e in set_eps]
                else:
                    if None not in upstream:
                        raise ConfigError(f"step '{step.step_id}' slot '{slot}' needs a set step, '{up}' maps over episodes")
                    inputs[slot] = upstream[None].key
                    deps.append((up, None))
                    slot_deps[slot] = (up, None)
            spec = KeySpec(stage=stage.name, version=stage.version, params=pdict, inputs=inputs, backend=backend)
            made[None] = PlanItem(step, stage, None, spec, params, deps, in_stages, slot_deps=slot_deps,
                                  set_episodes=set_eps, many_slots=many)
        keys[step.step_id] = made
        items.extend(made.values())
    hash_cache.save()
    wanted = set(only) if only else None
    for it in items:
        it.cached = store.exists(it.stage.name, it.key)
        if not it.cached:
            it.reason = _why(store, it)
    if wanted is not None:
        items = [it for it in items if it.step.step_id in wanted]
    return Plan(items, store)


# --- execution of one item (runs inside any executor) ------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Task:
    store_url: str
    stage: str
    step: str
    episode: str | None
    spec_json: str
    inputs: dict[str, Any]  # slot -> key | list[key] | None
    input_stages: dict[str, str]
    source: Any = None


@dataclasses.dataclass(frozen=True)
class TaskResult:
    ok: bool
    key: str
    reason: str = ""
    seconds: float = 0.0
    raced: bool = False  # another writer committed the same key first
    full: bool = False  # the disk ran out of space: every later write would fail the same way


@contextlib.contextmanager
def _key_lock(store: Store, key: str) -> Iterator[None]:
    """An exclusive lock per key on local stores (released by the OS if the process dies)."""
    if not store.local:
        yield
        return
    lock_dir = Path(store.root) / ".locks"
    lock_dir.mkdir(parents=True, exist_ok=True)
    with open(lock_dir / f"{key}.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def execute(task: Task, progress: Callable[[float, str], None] | None = None) -> TaskResult:
    """Run one stage on one episode (or set) and commit its artifact. Never raises for stage errors."""
    t0 = time.perf_counter()
    spec = KeySpec.model_validate_json(task.spec_json)
    store = Store(task.store_url)
    try:
        stage = get_stage(task.stage)
        with _key_lock(store, spec.key):
            if store.exists(stage.name, spec.key):
                return TaskResult(True, spec.key, "written by another process", time.perf_counter() - t0, raced=True)
            params = stage.parse_params(spec.params)
            inputs: dict[str, Any] = {}
            for slot, ref in task.inputs.items():
                st = task.input_stages.get(slot)
                if ref is None:
                    inputs[slot] = None
                elif isinstance(ref, list):
                    inputs[slot] = [store.open(st, k) for k in ref]
                else:
                    inputs[slot] = store.open(st, ref)
            scratch = tempfile.mkdtemp(prefix=f"dppipe-{stage.name}-")
            try:
                ctx = Context(params=params, inputs=inputs, episode=task.episode, key=spec.key,
                              progress=progress or (lambda f, m="": None), scratch=scratch, source=task.source)
                out = stage.run(ctx)
                if not isinstance(out, Outputs):
                    raise DppipeError(f"stage '{stage.name}' returned {type(out).__name__}, not Outputs")
                check_outputs(stage, params, out)
                schema = stage.outputs(params)
                with store.writer(spec, task.episode) as w:
                    for name, arr in out.arrays.items():
                        w.write_array(name, arr, compress=schema[name].compress)
                    for name, data in out.files.items():
                        w.write_file(name, data)
                    w.attrs.update(out.attrs)
                    w.metrics.update(out.metrics)
                    w.derived.update(out.derived)
                    w.code_fingerprint = stage.fingerprint()
                raced = not w.committed
            finally:
                shutil.rmtree(scratch, ignore_errors=True)
        return TaskResult(True, spec.key, "", time.perf_counter() - t0, raced=raced)
    except DppipeError as exc:
        return TaskResult(False, spec.key, str(exc).splitlines()[0] if str(exc) else type(exc).__name__, time.perf_counter() - t0)
    except Exception as exc:  # a bug in a stage: keep the traceback's last line and the type
        if is_disk_full(exc):
            return TaskResult(False, spec.key, store.full_message(exc.filename), time.perf_counter() - t0, full=True)
        tb = traceback.format_exc(limit=-3).strip().splitlines()
        where = next((ln.strip() for ln in reversed(tb) if ln.strip().startswith("File ")), "")
        return TaskResult(False, spec.key, f"{type(exc).__name__}: {exc} [{where}]", time.perf_counter() - t0)


# --- executors ---------------------------------------------------------------------------------------


class Executor(abc.ABC):
    """Runs tasks; yields (task, result) as they finish. A Ray executor implements the same method."""

    @abc.abstractmethod
    def map(self, tasks: list[Task]) -> Iterator[tuple[Task, TaskResult]]:
        """Run every task (in any order, in any process); yield each with its result as it ends."""

    def close(self) -> None:
        pass


class InlineExecutor(Executor):
    def map(self, tasks):
        for t in tasks:
            yield t, execute(t)


class ProcessExecutor(Executor):
    """A pool of worker processes (spawned, so no thread or lock state is inherited)."""

    def __init__(self, workers: int):
        import concurrent.futures as cf
        import multiprocessing as mp

        from dppipe.runtime import threads_per_worker
        from dppipe.stage import registered_modules

        self.workers = workers
        self._pool = cf.ProcessPoolExecutor(
            max_workers=workers, mp_context=mp.get_context("spawn"),
            initializer=_init_worker, initargs=(registered_modules(), threads_per_worker(workers)),
        )

    def map(self, tasks):
        import concurrent.futures as cf

        futures = {self._pool.submit(execute, t): t for t in tasks}
        for fut in cf.as_completed(futures):
            t = futures[fut]
            try:
                yield t, fut.result()
            except Exception as exc:  # the worker died
                spec = KeySpec.model_validate_json(t.spec_json)
                yield t, TaskResult(False, spec.key, f"worker process died: {type(exc).__name__}: {exc}")

    def close(self):
        self._pool.shutdown(wait=True, cancel_futures=True)


def _init_worker(modules: list[str], threads: int = 1) -> None:
    """Workers share the cores (a thread budget each) and register the parent's stages (incl. plugins)."""
    import importlib

    from dppipe.runtime import limit_threads

    limit_threads(threads)

    for mod in modules:
        importlib.import_module(mod)


def make_executor(workers: int) -> Executor:
    return InlineExecutor() if workers <= 1 else ProcessExecutor(workers)


# --- the runner --------------------------------------------------------------------------------------


@dataclasses.dataclass
class RunSummary:
    events: list[Event]
    plan: Plan
    keys: dict[tuple[str, str | None], str]  # (step, episode) -> key committed or cached

    @property
    def failed(self) -> list[Event]:
        return [e for e in self.events if e.kind == "FAIL"]

    @property
    def ok(self) -> bool:
        return not self.failed

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for e in self.events:
            out[e.kind] = out.get(e.kind, 0) + 1
        return out


class Runner:
    def __init__(
        self,
        store: Store,
        executor: Executor | None = None,
        on_event: Callable[[Event], None] | None = None,
        progress: bool = False,
    ):
        self.store = store
        self.executor = executor or InlineExecutor()
        self.on_event = on_event
        self.progress = progress
        self.events: list[Event] = []

    def _emit(self, ev: Event) -> None:
        self.events.append(ev)
        if self.on_event:
            self.on_event(ev)

    def run(self, pl: Plan) -> RunSummary:
        store = self.store
        done: dict[tuple[str, str | None], str] = {}
        failed: set[tuple[str, str | None]] = set()
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                       console=Console(stderr=True), disable=not self.progress, transient=False)
        full = ""
        with bar:
            for step_id, items in pl.by_step().items():
                tasks: list[Task] = []
                by_task: dict[int, PlanItem] = {}
                for it in items:
                    node = (step_id, it.episode)
                    bad = [d for d in it.deps if d in failed]
                    if it.episode is None and bad and it.stage.mode == "set":
                        it = self._rekey_without(it, failed, done)
                        if it is None:
                            failed.add(node)
                            continue
                    elif bad:
                        self._emit(Event("SKIP", step_id, it.stage.name, it.episode, it.key, f"upstream failed: {bad[0][0]}"))
                        failed.add(node)
                        continue
                    it = self._rebind(it, done)
                    if store.exists(it.stage.name, it.key):
                        self._emit(Event("HIT", step_id, it.stage.name, it.episode, it.key))
                        done[node] = it.key
                        self._after_success(it, hit=True)
                        continue
                    self._emit(Event("MISS", step_id, it.stage.name, it.episode, it.key, it.reason or _why(store, it)))
                    t = Task(store.url, it.stage.name, step_id, it.episode, it.spec.model_dump_json(),
                             dict(it.spec.inputs) if it.stage.mode != "source" else {}, it.input_stages, it.source)
                    tasks.append(t)
                    by_task[id(t)] = it
                if not tasks:
                    continue
                job = bar.add_task(f"{step_id}", total=len(tasks))
                for t, res in self.executor.map(tasks):
                    it = by_task[id(t)]
                    node = (step_id, it.episode)
                    if res.ok:
                        store.clear_failure(it.stage.name, res.key)
                        self._after_success(it)
                        done[node] = res.key
                        self._emit(Event("RUN", step_id, it.stage.name, it.episode, res.key,
                                         "written by another process" if res.raced else "", res.seconds))
                    else:
                        if not res.full:  # a full disk takes no failure record either
                            store.record_failure(it.stage.name, res.key, it.episode, res.reason)
                        else:
                            full = res.reason
                        failed.add(node)
                        self._emit(Event("FAIL", step_id, it.stage.name, it.episode, res.key, res.reason, res.seconds))
                    bar.advance(job)
                if full:  # nothing later can be written either: stop, one line, what was committed stays
                    raise StoreError(full)
        return RunSummary(list(self.events), pl, done)

    def _after_success(self, it: PlanItem, hit: bool = False) -> None:
        # the episode index only feeds `plan`'s reasons; a hit leaves it as it is (no write per item)
        if not hit:
            self.store.index_episode(it.step.step_id, it.episode or "_set", it.spec)
        if it.step.ref and self.store.get_ref(it.step.ref) != (it.stage.name, it.key):
            self.store.set_ref(it.step.ref, it.stage.name, it.key)

    def _rebind(self, it: PlanItem, done) -> PlanItem:
        """Inputs as upstream actually produced them (a set item that ran over fewer episodes has
        another key than planned, and so has everything downstream of it)."""
        inputs = dict(it.spec.inputs)
        for slot, dep in it.slot_deps.items():
            if isinstance(dep, list):
                if all(d in done for d in dep):
                    inputs[slot] = [done[d] for d in dep]
            elif dep in done:
                inputs[slot] = done[dep]
        if inputs == it.spec.inputs:
            return it
        spec = it.spec.model_copy(update={"inputs": inputs})
        return dataclasses.replace(it, spec=spec, reason=(it.reason + "; " if it.reason else "") + "upstream re-keyed")

    def _rekey_without(self, it: PlanItem, failed, done) -> PlanItem | None:
        """A set stage runs over the episodes that made it through every `many` slot; its key then
        names only those."""
        good = [e for e in it.set_episodes if all((up, e) in done for up in it.many_slots.values())]
        if it.many_slots and not good:
            self._emit(Event("SKIP", it.step.step_id, it.stage.name, None, it.key, "no episode made it through upstream"))
            return None
        inputs = dict(it.spec.inputs)
        for slot, up in it.many_slots.items():
            inputs[slot] = [done[(up, e)] for e in good]
        for (up, e) in it.deps:
            if e is None and (up, None) in failed:
                self._emit(Event("SKIP", it.step.step_id, it.stage.name, None, it.key, f"upstream failed: {up}"))
                return None
        spec = it.spec.model_copy(update={"inputs": inputs})
        n_bad = len(it.set_episodes) - len(good)
        return dataclasses.replace(it, spec=spec, reason=f"{n_bad} episode(s) failed upstream; running over {len(good)}")


# --- one stage, outside a pipeline -------------------------------------------------------------------


def run_stage(
    store: Store,
    stage_name: str,
    params: dict[str, Any] | None = None,
    inputs: dict[str, str | list[str] | None] | None = None,
    episode: str | None = None,
    source: Any = None,
) -> str:
    """Run (or hit) one stage with explicit input keys; returns the artifact key. Raises on failure."""
    stage = get_stage(stage_name)
    p = stage.parse_params(params or {})
    inputs = dict(inputs or {})
    unknown = set(inputs) - set(stage.slots)
    if unknown:
        raise ConfigError(f"stage '{stage_name}' has no slots {sorted(unknown)}; slots: {', '.join(stage.slots) or 'none'}")
    in_stages: dict[str, str] = {}
    for slot, ref in inputs.items():
        if ref is None:
            continue
        first = ref[0] if isinstance(ref, list) else ref
        in_stages[slot] = store.find(first) if first else ""
    key_inputs = {k: v for k, v in inputs.items() if v is not None}
    if stage.mode == "source":
        if source is None:
            raise ConfigError(f"stage '{stage_name}' needs `source` (an EpisodeFiles from discover())")
        key_inputs = {"content": source.content}
        episode = episode or source.name
    spec = KeySpec(stage=stage.name, version=stage.version, params=p.model_dump(mode="json"), inputs=key_inputs,
                   backend=stage.backend(p))
    if store.exists(stage.name, spec.key):
        return spec.key
    res = execute(Task(store.url, stage.name, stage.name, episode, spec.model_dump_json(),
                       inputs if stage.mode != "source" else {}, in_stages, source))
    if not res.ok:
        store.record_failure(stage.name, spec.key, episode, res.reason)
        raise DppipeError(f"{stage_name} on {episode or 'the set'} failed: {res.reason}")
    store.clear_failure(stage.name, spec.key)
    store.index_episode(stage.name, episode or "_set", spec)
    return spec.key
