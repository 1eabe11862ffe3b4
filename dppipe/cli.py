"""The `dppipe` command. Imports nothing heavy at start-up: `dppipe --help` loads no torch or mujoco.

Results go to stdout; progress and diagnostics to stderr. A DppipeError becomes a one-line message and
exit code 1; anything else is a bug and shows its traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from dppipe.errors import ConfigError, DppipeError

app = typer.Typer(
    name="dppipe",
    help="Egocentric human-hand videos -> a dexterous robot-hand point policy, staged and content-addressed.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
models_app = typer.Typer(help="Model files for the embedded backends.", no_args_is_help=True)
app.add_typer(models_app, name="models")

REPO = Path(__file__).resolve().parent.parent
MANIFESTS = REPO / "manifests"
DEFAULT_PIPELINE = MANIFESTS / "pick_place.yaml"

StoreOpt = Annotated[
    str, typer.Option("--store", envvar="DPPIPE_STORE", help="Store root: a folder or an fsspec URL.")
]
WorkersOpt = Annotated[int, typer.Option("--workers", "-j", min=1, help="Worker processes (1 = inline).")]
ManifestOpt = Annotated[Optional[Path], typer.Option("--manifest", "-m", help="Pipeline YAML (default: manifests/pick_place.yaml).")]


def _err(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)


def _store(url: str):
    from dppipe.store import Store

    return Store(url)


def _console():
    from rich.console import Console

    return Console(soft_wrap=True)


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True, soft_wrap=True)


def main() -> None:  # pragma: no cover - entry point
    from dppipe.runtime import set_defaults

    set_defaults()
    try:
        app()
    except DppipeError as exc:
        _err(str(exc))
        sys.exit(1)


# --- pipelines ---------------------------------------------------------------------------------------


def _load(manifest: Path | None):
    from dppipe.manifest import load_pipeline

    return load_pipeline(manifest or DEFAULT_PIPELINE)


def _subpipeline(pipe, targets: list[str] | None):
    """The steps needed for `targets` (and the targets), in pipeline order."""
    if not targets:
        return pipe
    from dppipe.stage import get_stage

    by_id = {s.step_id: s for s in pipe.steps}
    for t in targets:
        pipe.step(t)  # raises with the list of steps
    need: set[str] = set()
    todo = list(targets)
    while todo:
        sid = todo.pop()
        if sid in need:
            continue
        need.add(sid)
        step = by_id[sid]
        try:
            stage = get_stage(step.stage)
        except ConfigError as exc:
            raise ConfigError(f"pipeline '{pipe.name}', step '{step.step_id}': {exc}") from None
        for slot, decl in stage.slots.items():
            up = step.inputs.get(slot, decl.default)
            if up in by_id:
                todo.append(up)
    return pipe.model_copy(update={"steps": [s for s in pipe.steps if s.step_id in need]})


def _override(pipe, step_ids: list[str], params: dict):
    if not params:
        return pipe
    steps = []
    for s in pipe.steps:
        if s.step_id in step_ids:
            s = s.model_copy(update={"params": {**s.params, **params}})
        steps.append(s)
    return pipe.model_copy(update={"steps": steps})


def _run_pipeline(pipe, base: Path, store_url: str | None, sources, workers: int, events_path: Path | None = None,
                  quiet: bool = False):
    """Plan and run; print a summary; return the RunSummary. Exit code 1 if anything failed."""
    from dppipe.manifest import resolve_sources
    from dppipe.run import Runner, make_executor, plan

    store = _store(store_url or pipe.store or str(Path.cwd() / "cache"))
    if sources is None and pipe.synth:
        from dppipe.demo import ensure_synth

        ensure_synth(pipe, base)
    srcs = resolve_sources(pipe, base, sources)
    pl = plan(pipe, store, srcs)
    err = _stderr_console()
    ev_file = open(events_path, "a") if events_path else None

    def on_event(ev):
        if ev_file:
            ev_file.write(json.dumps(ev.__dict__) + "\n")
            ev_file.flush()
        if ev.kind in ("FAIL", "SKIP") or (ev.kind == "MISS" and not quiet):
            style = {"FAIL": "red", "SKIP": "yellow", "MISS": "cyan"}[ev.kind]
            err.print(f"[{style}]{ev.line()}[/{style}]", highlight=False)

    ex = make_executor(workers)
    try:
        summary = Runner(store, ex, on_event, progress=sys.stderr.isatty() or not quiet).run(pl)
    finally:
        ex.close()
        if ev_file:
            ev_file.close()
    _print_summary(summary)
    return summary


def _print_summary(summary) -> None:
    from rich.table import Table

    con = _console()
    per: dict[str, dict[str, int]] = {}
    for e in summary.events:
        per.setdefault(e.step, {}).setdefault(e.kind, 0)
        per[e.step][e.kind] += 1
    t = Table(title="run summary", show_lines=False)
    for col in ("step", "cached", "ran", "failed", "skipped"):
        t.add_column(col)
    for step, c in per.items():
        t.add_row(step, str(c.get("HIT", 0)), str(c.get("RUN", 0)), str(c.get("FAIL", 0)), str(c.get("SKIP", 0)))
    con.print(t)
    if summary.failed:
        ft = Table(title=f"{len(summary.failed)} failed (recorded under failures/; a rerun retries them)")
        for col in ("step", "episode", "reason"):
            ft.add_column(col, overflow="fold")
        for e in summary.failed:
            ft.add_row(e.step, e.episode or "(set)", e.reason)
        con.print(ft)


@app.command("plan")
def plan_cmd(
    manifest: Annotated[Path, typer.Argument(help="Pipeline YAML.")],
    store: StoreOpt = "",
    sources: Annotated[Optional[Path], typer.Option(help="Folder of episodes (overrides the manifest).")] = None,
):
    """Print each (step, episode) as cached or to run, with the reason. Runs nothing."""
    from rich.table import Table

    from dppipe.manifest import resolve_sources
    from dppipe.run import plan

    pipe, base = _load(manifest)
    st = _store(store or pipe.store or str(Path.cwd() / "cache"))
    pl = plan(pipe, st, resolve_sources(pipe, base, sources))
    t = Table(title=f"plan for {pipe.name} ({st.url})")
    for col in ("step", "episode", "key", "status"):
        t.add_column(col, overflow="fold")
    n_run = 0
    for it in pl.items:
        status = "cached" if it.cached else f"run: {it.reason}"
        n_run += not it.cached
        t.add_row(it.step.step_id, it.episode or "(set)", it.key[:12], status)
    con = _console()
    con.print(t)
    con.print(f"{len(pl.items) - n_run} cached, {n_run} to run")


@app.command("run")
def run_cmd(
    manifest: Annotated[Path, typer.Argument(help="Pipeline YAML.")],
    store: StoreOpt = "",
    sources: Annotated[Optional[Path], typer.Option(help="Folder of episodes (overrides the manifest).")] = None,
    workers: WorkersOpt = 1,
    only: Annotated[Optional[list[str]], typer.Option("--until", help="Run only what these steps need.")] = None,
    events: Annotated[Optional[Path], typer.Option(help="Append runner events here as JSON lines.")] = None,
):
    """Run a pipeline: only what has no committed artifact runs."""
    pipe, base = _load(manifest)
    summary = _run_pipeline(_subpipeline(pipe, only), base, store or None, sources, workers, events)
    raise typer.Exit(0 if summary.ok else 1)


def _stage_command(targets: list[str], sources: Path | None, manifest: Path | None, store: str, workers: int,
                   overrides: dict | None = None, override_steps: list[str] | None = None):
    pipe, base = _load(manifest)
    pipe = _override(pipe, override_steps or targets, {k: v for k, v in (overrides or {}).items() if v is not None})
    summary = _run_pipeline(_subpipeline(pipe, targets), base, store or None,
                            Path(sources).resolve() if sources else None, workers)
    _name_results(summary, [pipe.step(t).step_id for t in targets])
    return summary


def _name_results(summary, targets: list[str]) -> None:
    """Leave a ref to every result a stage command made (`<step>/<episode>`, or `<step>` for a set step
    that names no ref of its own), so `gc` keeps what the user asked for."""
    store = summary.plan.store
    for it in summary.plan.items:
        sid = it.step.step_id
        key = summary.keys.get((sid, it.episode))
        if sid not in targets or key is None or (it.episode is None and it.step.ref):
            continue
        name = f"{sid}/{it.episode}" if it.episode else sid
        if store.get_ref(name) != (it.stage.name, key):
            store.set_ref(name, it.stage.name, key)


SourcesArg = Annotated[Optional[Path], typer.Argument(help="Folder of episodes (default: the manifest's).")]


@app.command("ingest")
def ingest_cmd(sources: SourcesArg = None, manifest: ManifestOpt = None, store: StoreOpt = "", workers: WorkersOpt = 1):
    """Ingest a folder of episodes into source artifacts."""
    raise typer.Exit(0 if _stage_command(["ingest"], sources, manifest, store, workers).ok else 1)


@app.command("extract")
def extract_cmd(sources: SourcesArg = None, manifest: ManifestOpt = None, store: StoreOpt = "", workers: WorkersOpt = 1):
    """Object points (T, K, 128, 3) and six hand keypoints (T, 6, 3) for every episode."""
    raise typer.Exit(0 if _stage_command(["depth_lift", "hand_track"], sources, manifest, store, workers).ok else 1)


@app.command("tokenize")
def tokenize_cmd(sources: SourcesArg = None, manifest: ManifestOpt = None, store: StoreOpt = "", workers: WorkersOpt = 1):
    """Build the training dataset from extracted episodes."""
    raise typer.Exit(0 if _stage_command(["tokenize"], sources, manifest, store, workers).ok else 1)


@app.command("train")
def train_cmd(
    sources: SourcesArg = None,
    stage: Annotated[str, typer.Option("--stage", help="pretrain | finetune")] = "finetune",
    arch: Annotated[Optional[str], typer.Option(help="dpp | no-ar | point-policy | joint-space")] = None,
    from_: Annotated[Optional[str], typer.Option("--from", help="none (from scratch), or the step to start from")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Optimiser steps.")] = None,
    manifest: ManifestOpt = None,
    store: StoreOpt = "",
    workers: WorkersOpt = 1,
):
    """Train the policy (pretrain without contacts, or finetune with the contact channel)."""
    if stage not in ("pretrain", "finetune"):
        raise DppipeError(f"--stage must be pretrain or finetune, got '{stage}'")
    pipe, base = _load(manifest)
    if from_ is not None:  # `none`: train from scratch; else the step whose checkpoint to start from
        init = None if from_ == "none" else pipe.step(from_).step_id
        pipe = pipe.model_copy(update={"steps": [
            s.model_copy(update={"inputs": {**s.inputs, "init": init}}) if s.step_id == stage else s
            for s in pipe.steps]})
    pipe = _override(pipe, [stage], {k: v for k, v in {"arch": arch, "steps": steps}.items() if v is not None})
    summary = _run_pipeline(_subpipeline(pipe, [stage]), base, store or None, sources, workers)
    raise typer.Exit(0 if summary.ok else 1)


@app.command("retarget")
def retarget_cmd(sources: SourcesArg = None, manifest: ManifestOpt = None, store: StoreOpt = "", workers: WorkersOpt = 1):
    """Map six-keypoint trajectories onto the robot hand (IK) for every episode."""
    raise typer.Exit(0 if _stage_command(["ik_retarget"], sources, manifest, store, workers).ok else 1)


@app.command("deploy")
def deploy_cmd(
    sources: SourcesArg = None,
    target: Annotated[str, typer.Option(help="sim")] = "sim",
    manifest: ManifestOpt = None,
    store: StoreOpt = "",
    workers: WorkersOpt = 1,
):
    """Run the trained policy on the simulated robot and print the success table."""
    if target != "sim":
        raise DppipeError(f"--target '{target}' is not supported; targets: sim")
    summary = _stage_command(["deploy"], sources, manifest, store, workers)
    _print_deploy_tables(summary)
    raise typer.Exit(0 if summary.ok else 1)


def _print_deploy_tables(summary) -> None:
    st = _store_of(summary)
    for (step, ep), key in summary.keys.items():
        if ep is None and step.startswith("deploy"):
            art = st.open("deploy", key)
            md = art.attrs.get("table_markdown")
            if md:
                typer.echo(md)


def _store_of(summary):
    return summary.plan.store


@app.command("annotate-contacts")
def annotate_cmd(
    sources: SourcesArg = None,
    auto: Annotated[bool, typer.Option("--auto", help="Propose contacts from fingertip-object proximity.")] = False,
    serve: Annotated[bool, typer.Option("--serve", help="Open the browser annotator.")] = False,
    host: Annotated[str, typer.Option(help="Address to bind the annotator to.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port (0 = any free port).")] = 8765,
    import_: Annotated[Optional[Path], typer.Option("--import", help="Import labels (CSV or JSON intervals).")] = None,
    export: Annotated[Optional[Path], typer.Option("--export", help="Export the current labels (CSV or JSON).")] = None,
    manifest: ManifestOpt = None,
    store: StoreOpt = "",
    workers: WorkersOpt = 1,
):
    """Per-frame five-bit fingertip contacts: automatic proposals, then review in a browser."""
    if not (auto or serve or import_ or export):
        auto = True
    summary = _stage_command(["contact_annotate"], sources, manifest, store, workers)
    if not summary.ok:
        raise typer.Exit(1)
    st = _store_of(summary)
    proposals = {ep: k for (step, ep), k in summary.keys.items() if step == "contact_annotate" and ep}
    if import_ or export:
        from dppipe import contacts as C

        if import_:
            for ep, key in C.import_labels(st, proposals, import_).items():
                typer.echo(f"{ep}\t{key}")
        if export:
            C.export_labels(st, proposals, export)
            typer.echo(f"wrote {export}")
    if serve:
        from dppipe.annotate.server import serve as serve_annotator

        serve_annotator(st, proposals, host=host, port=port)


# --- the store's own commands ------------------------------------------------------------------------


@app.command("status")
def status_cmd(store: StoreOpt = "cache"):
    """Artifacts per stage, failures with reasons, and artifacts whose stage code changed unversioned."""
    from rich.table import Table

    from dppipe.stage import all_stages

    st = _store(store)
    stages = all_stages()
    con = _console()
    t = Table(title=f"store {st.url}")
    for col in ("stage", "artifacts", "incomplete"):
        t.add_column(col)
    stale = []
    for name in st.stages():
        n = bad = 0
        for _, key in st.iter_keys(name):
            if not st.exists(name, key):
                bad += 1
                continue
            n += 1
            stage = stages.get(name)
            if stage is not None:
                m = st.manifest(name, key)
                if m.spec.version == stage.version and m.code_fingerprint and m.code_fingerprint != stage.fingerprint():
                    stale.append((name, key, m.episode))
        t.add_row(name, str(n), str(bad))
    con.print(t)
    fails = st.failures()
    if fails:
        ft = Table(title=f"{len(fails)} failures")
        for col in ("stage", "episode", "key", "reason"):
            ft.add_column(col, overflow="fold")
        for f in sorted(fails, key=lambda f: (f["stage"], f.get("episode") or "")):
            ft.add_row(f["stage"], f.get("episode") or "(set)", f["key"][:12], f["reason"])
        con.print(ft)
    if stale:
        con.print(f"[yellow]{len(stale)} artifact(s) were made by stage code that has changed since, "
                  "while the stage's version did not (bump `version` if the output's meaning changed):[/yellow]")
        for name, key, ep in stale[:50]:
            con.print(f"  {name} {key[:12]} {ep or ''}")
    refs = st.refs()
    if refs:
        con.print("refs: " + ", ".join(f"{n} -> {s}/{k[:12]}" for n, (s, k) in sorted(refs.items())))


@app.command("show")
def show_cmd(
    key: Annotated[str, typer.Argument(help="A key, a unique key prefix, stage/key or a ref name.")],
    store: StoreOpt = "cache",
    video: Annotated[Optional[Path], typer.Option(help="Draw masks, points and the hand over the frames.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the manifest as JSON.")] = False,
):
    """An artifact: its manifest, arrays (shapes, dtypes) and direct inputs."""
    st = _store(store)
    stage, key = st.resolve(key)
    art = st.open(stage, key)
    m = art.manifest
    if as_json:
        typer.echo(m.model_dump_json(indent=1))
    else:
        con = _console()
        con.print(f"[bold]{stage}[/bold] {key}")
        con.print(f"  episode: {m.episode}  version: {m.spec.version}  made: {m.ended} on {m.host}")
        if m.spec.backend:
            con.print(f"  backend: {m.spec.backend.name} {m.spec.backend.digest or ''}")
        con.print(f"  params: {json.dumps(m.spec.params, sort_keys=True)}")
        con.print("  inputs:")
        for slot, keys in art.input_keys().items():
            for k in keys:
                if stage == "ingest":
                    con.print(f"    {slot}: sha256 {k}")
                    continue
                try:
                    up = st.find(k)
                except DppipeError:
                    up = "(missing)"
                con.print(f"    {slot}: {up}/{k[:12]}")
        con.print("  arrays:")
        for name, info in m.arrays.items():
            con.print(f"    {name}: {tuple(info.shape)} {info.dtype}")
        if m.files:
            con.print("  files: " + ", ".join(m.files))
        if m.metrics:
            con.print(f"  metrics: {json.dumps(m.metrics, sort_keys=True)}")
        if m.derived:
            con.print(f"  derived: {json.dumps(m.derived, sort_keys=True)}")
        small = {k: v for k, v in m.attrs.items() if len(json.dumps(v)) < 300}
        if small:
            con.print(f"  attrs: {json.dumps(small, sort_keys=True)}")
    if video:
        from dppipe.vision.overlay import render_artifact_video

        out = render_artifact_video(st, art, video)
        typer.echo(f"wrote {out}", err=True)


@app.command("lineage")
def lineage_cmd(
    key: Annotated[str, typer.Argument(help="A key, a unique key prefix, stage/key or a ref name.")],
    store: StoreOpt = "cache",
):
    """The whole upstream tree of an artifact, down to the source files and their sha256."""
    from rich.tree import Tree

    st = _store(store)
    stage, key = st.resolve(key)

    def node(stage: str, key: str, tree):
        m = st.manifest(stage, key)
        label = f"[bold]{stage}[/bold] {key[:12]}" + (f" {m.episode}" if m.episode else "")
        origin = m.attrs.get("origin")
        if origin:
            label += f" [magenta]({origin})[/magenta]"
        sub = tree.add(label) if tree is not None else Tree(label)
        if stage == "ingest":
            for role, f in m.attrs.get("source_files", {}).items():
                sub.add(f"{role}: {f['name']} sha256 {f['sha256']}")
            return sub
        for slot, ref in m.spec.inputs.items():
            for k in ref if isinstance(ref, list) else [ref]:
                try:
                    up = st.find(k)
                except DppipeError:
                    sub.add(f"{slot}: {k[:12]} (missing)")
                    continue
                node(up, k, sub.add(f"[dim]{slot}[/dim]"))
        for name, k in (m.derived or {}).items():
            if isinstance(k, str) and len(k) == 64:
                sub.add(f"[dim]derived from[/dim] {name} {k[:12]}")
        return sub

    _console().print(node(stage, key, None))


@app.command("verify")
def verify_cmd(
    store: StoreOpt = "cache",
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Report only; do not move broken artifacts aside.")] = False,
):
    """Re-check every artifact: a manifest, a key that matches it, every array's checksum."""
    from dppipe.verify import verify_store

    st = _store(store)
    problems, n = verify_store(st, fix=not dry_run)
    for p in problems:
        typer.echo(f"{p.stage}/{p.key[:12]}\t{p.what}")
    typer.echo(f"checked {n} artifacts: {len(problems)} problem(s)"
               + ("" if dry_run or not problems else " (moved aside; the next run recomputes them)"))
    raise typer.Exit(1 if problems else 0)


@app.command("compare")
def compare_cmd(
    store_a: Annotated[str, typer.Argument(help="A store (one run).")],
    store_b: Annotated[str, typer.Argument(help="Another store (the same pipeline run elsewhere).")],
    manifest: ManifestOpt = None,
):
    """Compare the bytes of the artifacts two stores hold under the same keys (runs with other threads,
    workers or machines); exit 1 and name the first differing stage (in the manifest's order) if any differ."""
    from dppipe.verify import compare_stores

    order = [s.stage for s in _load(manifest)[0].steps] if manifest else None
    n, diffs, only = compare_stores(_store(store_a), _store(store_b), order)
    for d in diffs:
        typer.echo(f"{d.stage}/{d.key[:12]}\t{d.episode or '(set)'}\t{d.what}")
    first = f"; the first differing stage is {diffs[0].stage}" if diffs else ""
    typer.echo(f"{n} artifacts under the same key: {len(diffs)} differ{first}; {len(only)} keys in one store only")
    raise typer.Exit(1 if diffs else 0)


@app.command("gc")
def gc_cmd(
    store: StoreOpt = "cache",
    dry_run: Annotated[bool, typer.Option("--dry-run", help="List what would be removed.")] = False,
    yes: Annotated[bool, typer.Option("--yes", "-y", help="Do not ask for confirmation on a terminal.")] = False,
    everything: Annotated[bool, typer.Option("--all", help="With no refs in the store: remove every artifact.")] = False,
):
    """Remove everything no ref reaches (refs and their upstream trees are kept).

    With no ref in the store it would remove every artifact: it refuses unless --all is given. Without
    --dry-run it asks for confirmation on a terminal (--yes skips the question)."""
    from dppipe.verify import gc_store

    st = _store(store)
    n_refs = len(st.refs())
    removed, kept = gc_store(st, dry_run=True)
    if not dry_run and removed and n_refs == 0 and not everything:
        typer.echo(f"gc: the store at {st.root} has no refs, so every one of its {len(removed)} artifacts is "
                   "unreachable; nothing removed (name results with a ref, or pass --all to remove them all)", err=True)
        raise typer.Exit(2)
    if not dry_run and removed and not yes and sys.stdin.isatty():
        if not typer.confirm(f"remove {len(removed)} artifacts that no ref reaches ({len(kept)} kept)?"):
            typer.echo("gc: nothing removed", err=True)
            raise typer.Exit(1)
    if not dry_run:
        removed, kept = gc_store(st, dry_run=False)
    for stage, key in removed:
        typer.echo(f"{'would remove' if dry_run else 'removed'} {stage}/{key}")
    typer.echo(f"{len(kept)} kept (reachable from {n_refs} refs), {len(removed)} "
               f"{'to remove' if dry_run else 'removed'}")


@models_app.command("fetch")
def models_fetch(
    dest: Annotated[Path, typer.Option(envvar="DPPIPE_MODELS", help="Models folder.")] = Path("models"),
):
    """Build the embedded hand tracker's model file from the last mediapipe wheel that ships it."""
    from dppipe.vision.models import fetch_models

    info = fetch_models(dest)
    typer.echo(json.dumps(info, indent=1, default=str))


@app.command("synth")
def synth_cmd(
    out: Annotated[Path, typer.Option(help="Folder to write episodes into.")] = Path("videos"),
    task: Annotated[str, typer.Option(help="Task name in the registry.")] = "pick-place",
    objects: Annotated[str, typer.Option(help="Comma-separated objects.")] = "bottle,box,ball,towel,teddy",
    episodes: Annotated[int, typer.Option(min=1, help="Episodes to synthesize in all; the objects take turns as the target.")] = 4,
    seed: Annotated[int, typer.Option(help="Same seed, same bytes.")] = 0,
    diverse: Annotated[bool, typer.Option(help="A pretraining corpus of many shapes and tasks.")] = False,
    resolution: Annotated[str, typer.Option(help="WxH of one view.")] = "640x360",
    attempts: Annotated[int, typer.Option(min=1, help="Runs of a pick whose grasp fails, each with a fresh draw of its script.")] = 4,
    mono: Annotated[bool, typer.Option(help="Film the left view alone (layout mono), as a head or phone camera does.")] = False,
    videos: Annotated[bool, typer.Option(help="Write the videos and sidecar; --no-videos writes the ground truth alone (about half the time), for training on it.")] = True,
    workers: WorkersOpt = 1,
):
    """Film human-hand demonstrations in the simulated world as ordinary stereo (or mono) videos with ground truth.
    With --workers N, N episodes at once in separate processes: the same folders as one process writes."""
    from dppipe.sim.synth import synthesize

    try:
        w, h = (int(v) for v in resolution.lower().split("x"))
    except ValueError:
        raise DppipeError(f"--resolution must look like 640x360, got '{resolution}'") from None
    dirs = synthesize(out, task=task, objects=[o.strip() for o in objects.split(",") if o.strip()], episodes=episodes,
                      seed=seed, diverse=diverse, resolution=(w, h), attempts=attempts,
                      layout="mono" if mono else "stereo_pair", videos=videos, workers=workers)
    import zarr

    failed = [d.name for d in dirs if not zarr.open_group(str(d / "ground_truth.zarr"), mode="r").attrs.get("success", True)]
    typer.echo(f"wrote {len(dirs)} episodes to {out}" + (f"; {len(failed)} failed every attempt: {', '.join(failed)}" if failed else ""))


@app.command("demo")
def demo_cmd(
    store: StoreOpt = "",
    workers: WorkersOpt = 2,
):
    """The whole path on the embedded default: synthesize, extract, annotate, tokenize, train, deploy."""
    from dppipe.demo import run_demo

    ok = run_demo(store or None, workers)
    raise typer.Exit(0 if ok else 1)


@app.command("sidecar-schema")
def sidecar_schema_cmd():
    """Print the JSON schema of the calibration sidecar."""
    from dppipe.io.sidecar import Sidecar

    typer.echo(json.dumps(Sidecar.model_json_schema(), indent=1))


@app.command("stages")
def stages_cmd():
    """List the registered stages."""
    from dppipe.stage import all_stages

    for name, st in sorted(all_stages().items()):
        slots = ", ".join(f"{k}<-{v.default}{'[]' if v.many else ''}" for k, v in st.slots.items())
        typer.echo(f"{name}\tv{st.version}\t{st.mode}\t{slots}")


if __name__ == "__main__":  # pragma: no cover
    main()
