"""The store on a folder, on file:// and on memory://; manifests; the registry; verify and gc."""

from __future__ import annotations

import json
import uuid

import numpy as np
import pytest
from typer.testing import CliRunner

import tests.stagelib  # noqa: F401
from dppipe.cli import app
from dppipe.errors import ConfigError, SchemaError, StoreError
from dppipe.manifest import KeySpec, Pipeline, Step, canonical_json, parse
from dppipe.stage import Outputs, check_outputs, get_stage, register, unregister
from dppipe.store import Store
from dppipe.verify import gc_store, verify_store


def _spec(**kw):
    return KeySpec(stage="t_double", version="1", params={"factor": 2.0, **kw}, inputs={"source": "a" * 64})


@pytest.fixture(params=["folder", "file", "memory"])
def store(request, tmp_path):
    if request.param == "folder":
        return Store(tmp_path / "s")
    if request.param == "file":
        return Store(f"file://{tmp_path}/s")
    return Store(f"memory://dppipe-test-{uuid.uuid4().hex}")


def test_write_read_roundtrip(store):
    spec = _spec()
    pts = np.random.default_rng(0).normal(size=(30, 4, 128, 3)).astype(np.float32)
    with store.writer(spec, "ep0") as w:
        w.write_array("points", pts)
        w.write_array("empty", np.zeros((0, 6, 3), np.float32))
        w.write_file("note.txt", b"hello")
        w.attrs["names"] = ["ball"]
    assert store.exists("t_double", spec.key)
    art = store.open("t_double", spec.key)
    got = art.array("points")
    assert np.array_equal(got, pts) and not got.flags.writeable
    assert art.array("empty").shape == (0, 6, 3)
    assert art.read_file("note.txt") == b"hello"
    assert art.attrs == {"names": ["ball"]} and art.episode == "ep0"
    with pytest.raises(StoreError, match="has no array 'nope'; arrays: points, empty"):
        art.array("nope")


def test_a_failed_write_leaves_nothing(store):
    spec = _spec(factor=9.0)
    with pytest.raises(RuntimeError):
        with store.writer(spec) as w:
            w.write_array("x", np.zeros(3))
            raise RuntimeError("boom")
    assert not store.exists("t_double", spec.key)


def test_second_writer_discards_its_copy(tmp_path):
    store = Store(tmp_path / "s")
    spec = _spec()
    with store.writer(spec) as a:
        a.write_array("x", np.ones(3))
    with store.writer(spec) as b:
        b.write_array("x", np.ones(3))
    assert a.committed and not b.committed
    assert not list((tmp_path / "s" / ".staging").iterdir())


def test_refs_and_resolve(store):
    spec = _spec()
    with store.writer(spec) as w:
        w.write_array("x", np.ones(2))
    store.set_ref("pick_place/finetune", "t_double", spec.key)
    assert store.get_ref("pick_place/finetune") == ("t_double", spec.key)
    assert store.refs() == {"pick_place/finetune": ("t_double", spec.key)}
    assert store.resolve("pick_place/finetune") == ("t_double", spec.key)
    assert store.resolve(spec.key[:10]) == ("t_double", spec.key)
    with pytest.raises(StoreError, match="bad ref name"):
        store.set_ref("../x", "t_double", spec.key)


def test_key_is_sha256_of_canonical_json():
    import hashlib

    spec = _spec()
    text = json.dumps(spec.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    assert canonical_json(spec) == text
    assert spec.key == hashlib.sha256(text.encode()).hexdigest()
    assert spec.scheme == "dppipe/1"
    # a golden key: if this changes, every cached artifact is orphaned; bump SCHEME on purpose
    assert KeySpec(stage="s", version="1").key == hashlib.sha256(
        b'{"backend":null,"inputs":{},"params":{},"scheme":"dppipe/1","stage":"s","version":"1"}').hexdigest()


def test_manifest_typo_names_the_key_and_the_valid_ones():
    with pytest.raises(ConfigError) as e:
        parse(Pipeline, {"name": "p", "steps": [{"stage": "ingest", "parmas": {}}]}, "p.yaml")
    assert str(e.value) == "p.yaml: unknown key 'steps.0.parmas'; valid keys: id, inputs, params, prefer_ref, ref, sources, stage"
    with pytest.raises(ConfigError, match=r"params of stage 't_double': unknown key 'factr'; valid keys: factor, fail_on, sleep_s"):
        get_stage("t_double").parse_params({"factr": 3})
    with pytest.raises(Exception):
        Step(stage="x").stage = "y"  # frozen


def test_registry_refuses_duplicates_and_lists_stages():
    with pytest.raises(ConfigError, match="no stage named 'nope'; registered stages: .*ingest.*t_double"):
        get_stage("nope")

    class Other(tests.stagelib.TDouble):
        name = "t_double"

    with pytest.raises(ConfigError, match="a stage named 't_double' is already registered"):
        register(Other)

    class Fresh(tests.stagelib.TDouble):
        name = "t_fresh"

    register(Fresh)
    assert get_stage("t_fresh").name == "t_fresh"
    unregister("t_fresh")


def test_schema_check_names_what_is_wrong():
    st = get_stage("t_double")
    p = st.parse_params({})
    ok = Outputs(arrays={"value": np.zeros(3), "big": np.zeros((3, 64), np.float32)})
    check_outputs(st, p, ok)
    for arrays, msg in [
        ({"value": np.zeros(3)}, "missing array 'big'"),
        ({"value": np.zeros(3, np.float32), "big": np.zeros((3, 64), np.float32)}, "'value' has dtype float32, declared float64"),
        ({"value": np.zeros(4), "big": np.zeros((3, 64), np.float32)}, "dim 'T' is 4 in 'value' but 3 in 'big'"),
        ({"value": np.full(3, np.nan), "big": np.zeros((3, 64), np.float32)}, "'value' holds NaN"),
        ({"value": np.zeros(3), "big": np.zeros((3, 64), np.float32), "x": np.zeros(1)}, "undeclared arrays ['x']"),
    ]:
        with pytest.raises(SchemaError, match=__import__("re").escape(msg)):
            check_outputs(st, p, Outputs(arrays=arrays))


def test_verify_finds_missing_manifest_and_wrong_key(tmp_path):
    store = Store(tmp_path / "s")
    a, b = _spec(factor=1.0), _spec(factor=2.0)
    for spec in (a, b):
        with store.writer(spec) as w:
            w.write_array("x", np.arange(4.0))
    # b's manifest claims another key; a loses its manifest (an unfinished write)
    mb = tmp_path / "s" / "t_double" / b.key[:2] / b.key / "manifest.json"
    doc = json.loads(mb.read_text())
    doc["spec"]["params"]["factor"] = 3.0
    mb.write_text(json.dumps(doc))
    (tmp_path / "s" / "t_double" / a.key[:2] / a.key / "manifest.json").unlink()
    problems, n = verify_store(store, fix=False)
    assert n == 2
    what = {p.key: p.what for p in problems}
    assert what[a.key].startswith("missing manifest.json")
    assert "spec hashes to" in what[b.key]


def test_verify_finds_an_edited_manifest_attribute(tmp_path):
    """Attributes (an ingest's calibration, a stage's metrics) live in manifest.json, outside the array
    checksums: the manifest's own checksum catches an edit to them; an untouched store verifies clean."""
    store = Store(tmp_path / "s")
    spec = _spec(factor=1.0)
    with store.writer(spec) as w:
        w.write_array("x", np.arange(4.0))
        w.attrs["fx"] = 500.0
    assert verify_store(store, fix=False) == ([], 1)
    path = tmp_path / "s" / "t_double" / spec.key[:2] / spec.key / "manifest.json"
    doc = json.loads(path.read_text())
    assert doc["checksum"]
    doc["attrs"]["fx"] = 50.0
    path.write_text(json.dumps(doc, indent=1))
    problems, _ = verify_store(store, fix=False)
    assert [p.key for p in problems] == [spec.key] and "manifest.json was edited" in problems[0].what


def test_gc_keeps_what_refs_reach(tmp_path):
    store = Store(tmp_path / "s")
    up, down, loose = _spec(factor=1.0), None, _spec(factor=7.0)
    with store.writer(up) as w:
        w.write_array("x", np.ones(1))
    down = KeySpec(stage="t_sum", version="1", params={}, inputs={"parts": [up.key]})
    for spec in (down, loose):
        with store.writer(spec) as w:
            w.write_array("x", np.ones(1))
    store.set_ref("keep", "t_sum", down.key)
    removed, kept = gc_store(store, dry_run=True)
    assert removed == [("t_double", loose.key)] and store.exists("t_double", loose.key)
    removed, kept = gc_store(store)
    assert not store.exists("t_double", loose.key)
    assert store.exists("t_double", up.key) and store.exists("t_sum", down.key)


def test_cli_show_lineage_status(tmp_path):
    from dppipe.testing import make_episode
    from tests.engine_fixtures import write_pipeline

    make_episode(tmp_path / "v", "e0", n_frames=3, size=(32, 24))
    pipe = write_pipeline(tmp_path / "p.yaml", sources=tmp_path / "v", t_double={"fail_on": []})
    store = str(tmp_path / "cache")
    r = CliRunner().invoke(app, ["run", str(pipe), "--store", store])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["lineage", "t/sum", "--store", store])
    assert r.exit_code == 0, r.output
    assert "t_sum" in r.output and "t_double" in r.output and "ingest" in r.output and "e0.mp4 sha256" in r.output
    key = Store(store).get_ref("t/sum")[1]
    r = CliRunner().invoke(app, ["show", key[:10], "--store", store])
    assert r.exit_code == 0 and "total: (1,) float64" in r.output and "parts: t_double/" in r.output
    r = CliRunner().invoke(app, ["status", "--store", store])
    assert r.exit_code == 0 and "t_double" in r.output and "refs: t/sum" in r.output


@pytest.mark.parametrize("compress", [False, True])
def test_artifacts_are_plain_zarr_v3(tmp_path, compress):
    """What the fast writer writes, zarr-python reads; and the reader accepts zarr-python's own chunks."""
    import zarr

    store = Store(tmp_path / "s")
    spec = _spec(factor=float(compress))
    rng = np.random.default_rng(1)
    arrays = {
        "f": rng.normal(size=(7, 5, 3)).astype(np.float32),
        "m": rng.integers(0, 2, size=(9, 2, 6, 4)).astype(np.uint8),
        "b": rng.integers(0, 2, size=(5, 3)).astype(bool),
        "i": np.arange(4, dtype=np.int64),
    }
    with store.writer(spec) as w:
        for k, v in arrays.items():
            w.write_array(k, v, compress=compress)
    g = zarr.open_group(store.artifact_path("t_double", spec.key), mode="r", zarr_format=3)
    art = store.open("t_double", spec.key)
    for k, v in arrays.items():
        assert np.array_equal(np.asarray(g[k][...]), v), k
        assert np.array_equal(art.array(k), v), k


def test_multi_chunk_arrays_roundtrip(tmp_path, monkeypatch):
    import dppipe.store as S

    monkeypatch.setattr(S, "CHUNK_BYTES", 100)
    store = Store(tmp_path / "s")
    spec = _spec(factor=42.0)
    x = np.arange(7 * 9, dtype=np.float64).reshape(7, 9)  # 72 bytes a row: one row per chunk
    with store.writer(spec) as w:
        w.write_array("x", x)
    assert np.array_equal(store.open("t_double", spec.key).array("x"), x)


def test_status_flags_code_changed_without_a_version_bump(tmp_path):
    from dppipe.testing import make_episode
    from tests.engine_fixtures import write_pipeline

    make_episode(tmp_path / "v", "e0", n_frames=3, size=(32, 24))
    pipe = write_pipeline(tmp_path / "p.yaml", sources=tmp_path / "v", t_double={"fail_on": ["e0"]})
    store = str(tmp_path / "cache")
    r = CliRunner().invoke(app, ["run", str(pipe), "--store", store])
    assert r.exit_code == 1
    r = CliRunner().invoke(app, ["status", "--store", store])
    assert "1 failures" in r.output and "e0: told to fail" in r.output
    # an artifact whose recorded code fingerprint differs from the stage's code today, same version
    st = Store(store)
    key = next(k for s, k in st.iter_keys("ingest"))
    path = tmp_path / "cache" / "ingest" / key[:2] / key / "manifest.json"
    doc = json.loads(path.read_text())
    doc["code_fingerprint"] = "0" * 64
    path.write_text(json.dumps(doc))
    r = CliRunner().invoke(app, ["status", "--store", store])
    assert "stage code that has changed since" in r.output and key[:12] in r.output


def test_a_file_in_the_store_root_is_no_stage(tmp_path):
    """The default store (`cache/`) keeps a README.md in its root: finding a key by prefix, listing and
    `dppipe show` look past it (they used to list it as a stage folder and crash)."""
    store = Store(tmp_path / "s")
    spec = _spec()
    with store.writer(spec) as w:
        w.write_array("x", np.ones(2))
    (tmp_path / "s" / "README.md").write_text("the store\n")
    assert store.stages() == ["t_double"]
    assert store.resolve(spec.key[:10]) == ("t_double", spec.key)
    assert [k for _, k in store.iter_keys()] == [spec.key]
    res = CliRunner().invoke(app, ["show", spec.key[:12], "--store", str(tmp_path / "s")])
    assert res.exit_code == 0, res.output
    assert spec.key in res.output


def test_cli_gc_refuses_to_empty_a_store_without_refs(tmp_path):
    from typer.testing import CliRunner

    from dppipe.cli import app

    store = Store(tmp_path / "s")
    spec = _spec(factor=3.0)
    with store.writer(spec) as w:
        w.write_array("x", np.ones(1))
    run = CliRunner().invoke
    res = run(app, ["gc", "--store", str(tmp_path / "s")])
    assert res.exit_code == 2 and "has no refs" in res.output and "--all" in res.output
    assert store.exists(spec.stage, spec.key)  # nothing lost
    res = run(app, ["gc", "--store", str(tmp_path / "s"), "--dry-run"])
    assert res.exit_code == 0 and "would remove" in res.output and store.exists(spec.stage, spec.key)
    res = run(app, ["gc", "--store", str(tmp_path / "s"), "--all"])
    assert res.exit_code == 0 and not store.exists(spec.stage, spec.key)


def test_stage_commands_leave_refs_that_gc_keeps(tmp_path):
    """A stage command (`dppipe ingest`, `extract`, ...) names each result it made `<step>/<episode>`, so a
    later `gc` keeps them; a rerun leaves the refs as they are."""
    from typer.testing import CliRunner

    from dppipe.cli import app
    from dppipe.testing import make_episode

    make_episode(tmp_path / "v", "e0", n_frames=3, size=(32, 24))
    make_episode(tmp_path / "v", "e1", n_frames=3, size=(32, 24), seed=1)
    (tmp_path / "p.yaml").write_text("name: i\nsteps:\n  - stage: ingest\n")
    args = ["ingest", str(tmp_path / "v"), "--manifest", str(tmp_path / "p.yaml"), "--store", str(tmp_path / "s")]
    run = CliRunner().invoke
    assert run(app, args).exit_code == 0
    store = Store(tmp_path / "s")
    refs = store.refs()
    assert set(refs) == {"ingest/e0", "ingest/e1"} and all(s == "ingest" for s, _ in refs.values())
    res = run(app, ["gc", "--store", str(tmp_path / "s"), "--yes"])
    assert res.exit_code == 0 and "2 kept" in res.output
    assert all(store.exists(s, k) for s, k in refs.values())
    assert run(app, args).exit_code == 0 and store.refs() == refs
