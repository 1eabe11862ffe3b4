"""The cache-behaviour matrix, asserted on the runner's events (never on timings)."""

from __future__ import annotations

import shutil

import pytest

import tests.stagelib  # noqa: F401  (registers the test stages)
from dppipe.manifest import load_pipeline
from dppipe.run import Runner, make_executor, plan
from dppipe.store import Store
from tests.engine_fixtures import make_videos, write_pipeline


def _run(tmp_path, store, sources, workers=1, **params):
    pipe, _ = load_pipeline(write_pipeline(tmp_path / "pipe.yaml", **params))
    ex = make_executor(workers)
    try:
        return Runner(store, ex).run(plan(pipe, store, sources))
    finally:
        ex.close()


def kinds(summary, kind):
    return sorted((e.step, e.episode) for e in summary.events if e.kind == kind)


@pytest.fixture
def world(tmp_path):
    videos = make_videos(tmp_path / "videos")
    store = Store(tmp_path / "cache")
    first = _run(tmp_path, store, videos)
    assert first.ok
    return tmp_path, store, videos, first


ALL_EPISODE_ITEMS = [(s, f"ep{i}") for s in ("ingest", "t_double") for i in range(3)]


def test_first_run_runs_everything(world):
    _, _, _, first = world
    assert kinds(first, "RUN") == sorted(ALL_EPISODE_ITEMS + [("t_sum", None)])
    assert not kinds(first, "HIT")


def test_same_inputs_hit(world):
    tmp_path, store, videos, first = world
    again = _run(tmp_path, store, videos)
    assert kinds(again, "RUN") == [] and kinds(again, "MISS") == []
    assert kinds(again, "HIT") == sorted(ALL_EPISODE_ITEMS + [("t_sum", None)])
    assert again.keys == first.keys


def test_param_change_recomputes(world):
    tmp_path, store, videos, _ = world
    s = _run(tmp_path, store, videos, t_double={"factor": 3.0})
    assert kinds(s, "RUN") == sorted([("t_double", f"ep{i}") for i in range(3)] + [("t_sum", None)])
    assert kinds(s, "HIT") == [("ingest", f"ep{i}") for i in range(3)]
    reasons = {e.reason for e in s.events if e.kind == "MISS" and e.step == "t_double"}
    assert reasons == {"new params (factor)"}


def test_downstream_param_change_recomputes_only_downstream(world):
    tmp_path, store, videos, _ = world
    s = _run(tmp_path, store, videos, t_sum={"offset": 1.0})
    assert kinds(s, "RUN") == [("t_sum", None)]


def test_input_change_recomputes(world):
    tmp_path, store, videos, _ = world
    from dppipe.testing import make_episode

    make_episode(videos, name="ep1", layout="mono", n_frames=4, size=(32, 24), seed=99)  # new bytes for ep1
    s = _run(tmp_path, store, videos)
    assert kinds(s, "RUN") == [("ingest", "ep1"), ("t_double", "ep1"), ("t_sum", None)]
    miss = {(e.step, e.episode): e.reason for e in s.events if e.kind == "MISS"}
    assert miss[("ingest", "ep1")] == "new input (content)"
    assert miss[("t_double", "ep1")] == "new input (source)"


def test_version_bump_recomputes(world, monkeypatch):
    tmp_path, store, videos, _ = world
    monkeypatch.setattr(tests.stagelib.TDouble, "version", "2")
    s = _run(tmp_path, store, videos)
    assert kinds(s, "RUN") == sorted([("t_double", f"ep{i}") for i in range(3)] + [("t_sum", None)])
    assert {e.reason for e in s.events if e.kind == "MISS" and e.step == "t_double"} == {"version bump 1 -> 2"}


def test_failed_run_leaves_no_entry(tmp_path):
    videos = make_videos(tmp_path / "videos")
    store = Store(tmp_path / "cache")
    s = _run(tmp_path, store, videos, t_double={"fail_on": ["ep1"]})
    assert not s.ok
    fail = [e for e in s.events if e.kind == "FAIL"]
    assert [(e.step, e.episode) for e in fail] == [("t_double", "ep1")]
    assert "ep1: told to fail" in fail[0].reason
    assert not store.exists("t_double", fail[0].key)
    assert store.failure("t_double", fail[0].key)["reason"] == fail[0].reason
    # the others went on, and the set stage ran over the episodes that made it
    assert ("t_double", "ep0") in kinds(s, "RUN") and ("t_double", "ep2") in kinds(s, "RUN")
    total = store.open("t_sum", s.keys[("t_sum", None)])
    assert total.attrs["episodes"] == ["ep0", "ep2"]
    # a rerun retries the failed one, and says why
    again = _run(tmp_path, store, videos, t_double={"fail_on": ["ep1"]})
    miss = [e for e in again.events if e.kind == "MISS" and e.step == "t_double"]
    assert [e.episode for e in miss] == ["ep1"] and miss[0].reason.startswith("failed before: ")


def test_bad_schema_is_a_failure_and_leaves_no_entry(tmp_path):
    import yaml

    videos = make_videos(tmp_path / "videos", n=1)
    store = Store(tmp_path / "cache")
    (tmp_path / "p.yaml").write_text(yaml.safe_dump({"name": "b", "steps": [{"stage": "ingest"}, {"stage": "t_bad_schema"}]}))
    pipe, _ = load_pipeline(tmp_path / "p.yaml")
    s = Runner(store).run(plan(pipe, store, videos))
    fail = s.failed
    assert len(fail) == 1 and "break its schema" in fail[0].reason and "declared dims ('T', 3)" in fail[0].reason
    assert not store.exists("t_bad_schema", fail[0].key)


def test_plan_reports_reasons_before_running(world):
    tmp_path, store, videos, _ = world
    pipe, _ = load_pipeline(write_pipeline(tmp_path / "p2.yaml", t_double={"factor": 5.0}))
    pl = plan(pipe, store, videos)
    status = {(it.step.step_id, it.episode): ("cached" if it.cached else it.reason) for it in pl.items}
    assert status[("ingest", "ep0")] == "cached"
    assert status[("t_double", "ep0")] == "new params (factor)"
    assert status[("t_sum", None)] == "new input (parts)"
    assert all(not store.exists(it.stage.name, it.key) for it in pl.items if not it.cached)


def test_keys_do_not_depend_on_paths_or_workers(world):
    tmp_path, store, videos, first = world
    other = tmp_path / "elsewhere" / "vids"
    shutil.copytree(videos, other)
    store2 = Store(tmp_path / "another-store")
    s = _run(tmp_path, store2, other, workers=2)
    assert s.ok and s.keys == first.keys


def test_process_pool_gives_same_artifacts(world):
    tmp_path, store, videos, first = world
    store2 = Store(tmp_path / "pool-store")
    s = _run(tmp_path, store2, videos, workers=2)
    key = first.keys[("t_double", "ep0")]
    assert (store2.open("t_double", key).array("value") == store.open("t_double", key).array("value")).all()
    assert s.keys == first.keys


def test_prefer_ref_substitutes_a_reviewed_artifact_with_the_same_inputs(world):
    """A person's reviewed output (a ref per episode) stands in for the step's own, only if made from the
    same inputs."""
    import yaml

    from dppipe.run import run_stage

    tmp_path, store, videos, first = world
    src0 = first.keys[("ingest", "ep0")]
    reviewed = run_stage(store, "t_double", {"factor": 10.0}, inputs={"source": src0}, episode="ep0")
    store.set_ref("reviewed/ep0", "t_double", reviewed)
    stale = run_stage(store, "t_double", {"factor": 11.0}, inputs={"source": first.keys[("ingest", "ep2")]}, episode="ep1")
    store.set_ref("reviewed/ep1", "t_double", stale)  # made from another episode's source: ignored
    pipe_doc = yaml.safe_load((tmp_path / "pipe.yaml").read_text())
    pipe_doc["steps"][1]["prefer_ref"] = "reviewed/{episode}"
    (tmp_path / "pref.yaml").write_text(yaml.safe_dump(pipe_doc))
    pipe, _ = load_pipeline(tmp_path / "pref.yaml")
    s = Runner(store).run(plan(pipe, store, videos))
    assert s.keys[("t_double", "ep0")] == reviewed
    assert s.keys[("t_double", "ep1")] == first.keys[("t_double", "ep1")]
    assert kinds(s, "RUN") == [("t_sum", None)]
    total = store.open("t_sum", s.keys[("t_sum", None)])
    assert total.manifest.spec.inputs["parts"][0] == reviewed


def test_downstream_of_a_rekeyed_set_step_reads_what_it_produced(tmp_path):
    """A set step that ran over fewer episodes than planned has another key; the step after it must
    read that key, not the planned one."""
    import yaml

    videos = make_videos(tmp_path / "videos")
    store = Store(tmp_path / "cache")
    doc = {"name": "chain", "steps": [{"stage": "ingest"}, {"stage": "t_double", "params": {"fail_on": ["ep1"]}},
                                      {"stage": "t_sum"}, {"stage": "t_after"}]}
    (tmp_path / "chain.yaml").write_text(yaml.safe_dump(doc))
    pipe, _ = load_pipeline(tmp_path / "chain.yaml")
    s = Runner(store).run(plan(pipe, store, videos))
    assert [(e.step, e.episode) for e in s.failed] == [("t_double", "ep1")]
    after = store.open("t_after", s.keys[("t_after", None)])
    assert after.spec.inputs["total"] == s.keys[("t_sum", None)]
    assert store.open("t_sum", s.keys[("t_sum", None)]).attrs["episodes"] == ["ep0", "ep2"]


def test_null_input_leaves_an_optional_slot_empty(world):
    """`inputs: {slot: null}` unbinds an optional slot from its default step (`train --from none`)."""
    import yaml

    from dppipe.errors import ConfigError

    tmp_path, store, videos, _ = world
    base = yaml.safe_load((tmp_path / "pipe.yaml").read_text())
    for inputs, given in (({}, True), ({"maybe": None}, False)):
        doc = dict(base, steps=base["steps"] + [{"stage": "t_opt", "inputs": inputs}])
        (tmp_path / "opt.yaml").write_text(yaml.safe_dump(doc))
        pipe, _ = load_pipeline(tmp_path / "opt.yaml")
        s = Runner(store).run(plan(pipe, store, videos))
        art = store.open("t_opt", s.keys[("t_opt", None)])
        assert bool(art.array("given")[0]) is given
        assert ("maybe" in art.spec.inputs) is given
    doc = dict(base, steps=base["steps"] + [{"stage": "t_after", "inputs": {"total": None}}])
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(doc))
    pipe, _ = load_pipeline(tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match="slot 'total' of stage 't_after' is not optional"):
        plan(pipe, store, videos)


def test_a_typo_in_an_optional_input_is_an_error(world):
    """An optional slot falls back to nothing only when its *default* step is absent; a step id the
    manifest names itself and the pipeline lacks is a typo, refused with the steps there are."""
    import yaml

    from dppipe.errors import ConfigError

    tmp_path, store, videos, _ = world
    base = yaml.safe_load((tmp_path / "pipe.yaml").read_text())
    doc = dict(base, steps=base["steps"] + [{"stage": "t_opt", "inputs": {"maybe": "t_summ"}}])
    (tmp_path / "typo.yaml").write_text(yaml.safe_dump(doc))
    pipe, _ = load_pipeline(tmp_path / "typo.yaml")
    with pytest.raises(ConfigError, match="reads slot 'maybe' from step 't_summ', which is not earlier") as e:
        plan(pipe, store, videos)
    assert "t_sum" in str(e.value) and "\n" not in str(e.value)


def test_synthesized_sources_are_made_again_when_the_synthesizer_changes(tmp_path, monkeypatch):
    import dppipe.demo as demo
    import dppipe.sim.synth as synth
    from dppipe.manifest import Pipeline

    calls = []

    def fake_synthesize(out, **kw):  # the caching is under test here, not the physics
        calls.append(kw["seed"])
        out.mkdir(parents=True)
        (out / "episode").write_text(str(kw["seed"]))

    monkeypatch.setattr(synth, "synthesize", fake_synthesize)
    pipe = Pipeline.model_validate({"name": "p", "sources": {"task": "videos"}, "steps": [{"stage": "ingest"}],
                                    "synth": {"task": {"episodes": 1, "seed": 5}}})
    demo.ensure_synth(pipe, tmp_path)
    demo.ensure_synth(pipe, tmp_path)
    assert calls == [5]  # same spec, same code: reused
    monkeypatch.setattr(demo, "synthesizer_fingerprint", lambda: "other code")
    demo.ensure_synth(pipe, tmp_path)
    assert calls == [5, 5] and (tmp_path / "videos" / "episode").read_text() == "5"


def test_a_full_disk_stops_the_run_with_one_line_and_keeps_what_was_committed(tmp_path, monkeypatch):
    """When the store's disk fills mid-stage, the run stops with "the store at X is full", writes no
    failure record (it would not fit either), leaves no half-written artifact or temp file, and what was
    committed before stays sound; with space again the same run resumes from there."""
    import errno

    import dppipe.zarrio as zio
    from dppipe.errors import StoreError
    from dppipe.verify import verify_store

    videos = make_videos(tmp_path / "videos")
    store = Store(tmp_path / "cache")
    real = zio._write
    writes = {"n": 0}

    def filling(path, data):
        if "t_double" in str(path) or ".staging" in str(path):
            writes["n"] += 1
            if writes["n"] > 6:  # the first t_double artifact commits, the second runs out of space
                raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data)

    monkeypatch.setattr(zio, "_write", filling)
    with pytest.raises(StoreError, match=r"the store at .*cache is full") as e:
        _run(tmp_path, store, videos)
    assert "\n" not in str(e.value)
    assert not list((tmp_path / "cache" / ".staging").iterdir())
    assert not (tmp_path / "cache" / "failures").exists() or not any((tmp_path / "cache" / "failures").rglob("*.json"))
    temp = __import__("re").compile(r"^\..+\.[0-9a-f]{32}$")  # Store._write_text's temp names
    assert not [p for p in (tmp_path / "cache").rglob("*") if temp.match(p.name)]
    committed = [k for _, k in store.iter_keys("t_double")]
    assert verify_store(store, fix=False) == ([], len(list(store.iter_keys())))
    monkeypatch.setattr(zio, "_write", real)
    again = _run(tmp_path, store, videos)
    assert again.ok and set(committed) <= {e.key for e in again.events if e.kind == "HIT"}


def test_metadata_writes_on_a_full_disk_say_so_and_leave_no_temp_file(tmp_path, monkeypatch):
    import errno
    from pathlib import Path

    from dppipe.errors import StoreError

    store = Store(tmp_path / "s")
    real = Path.write_text

    def full(self, *a, **k):
        real(self, "")  # the file is created, then nothing fits
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(StoreError, match="is full"):
        store.set_ref("a/b", "t_double", "0" * 64)
    monkeypatch.setattr(Path, "write_text", real)
    assert [p for p in (tmp_path / "s").rglob("*") if p.is_file()] == []


def test_compare_names_the_first_stage_whose_bytes_differ(tmp_path, monkeypatch):
    """Two runs of one pipeline: the same keys; where a stage's result depends on something outside its
    key (here a perturbed computation), `dppipe compare` names that stage first, with what differs."""
    from typer.testing import CliRunner

    import tests.stagelib as lib
    from dppipe.cli import app
    from dppipe.verify import compare_stores

    videos = make_videos(tmp_path / "videos")
    a, b = Store(tmp_path / "a"), Store(tmp_path / "b")
    assert _run(tmp_path, a, videos).ok
    assert _run(tmp_path, Store(tmp_path / "same"), videos).ok
    n, diffs, only = compare_stores(a, Store(tmp_path / "same"), ["ingest", "t_double", "t_sum"])
    assert n == 7 and diffs == [] and only == []
    real = lib.TDouble.run

    def perturbed(self, ctx):
        out = real(self, ctx)
        out.arrays["big"] = out.arrays["big"] + 1e-6 if ctx.episode == "ep1" else out.arrays["big"]
        return out

    monkeypatch.setattr(lib.TDouble, "run", perturbed)
    assert _run(tmp_path, b, videos).ok
    n, diffs, only = compare_stores(a, b, ["ingest", "t_double", "t_sum"])
    assert [(d.stage, d.episode, d.what) for d in diffs] == [("t_double", "ep1", "big")] and not only
    res = CliRunner().invoke(app, ["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--manifest", str(tmp_path / "pipe.yaml")])
    assert res.exit_code == 1 and "the first differing stage is t_double" in res.output and "ep1" in res.output
