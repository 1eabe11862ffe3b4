"""The contact stage in the store, the annotator's data side and its HTTP API, in-process."""

from __future__ import annotations

import http.client
import json
import threading

import numpy as np
import pytest

from dppipe import contacts as C
from dppipe.annotate.data import Annotator, current_labels, export_labels, import_labels
from dppipe.annotate.server import make_server
from dppipe.errors import ConfigError, DppipeError
from dppipe.manifest import KeySpec
from dppipe.run import run_stage
from dppipe.store import Store
from dppipe.testing import ingest_folder, make_episode


def _ball(n=128, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def write_upstream(store, episode, source_key, T, contact=None, seed=0):
    """Hand and object artifacts as hand_track / depth_lift would write them: a ball of radius 3 cm at
    0.5 m in front of the camera; thumb, index and middle tips touch it on frames [contact[0],
    contact[1]) (default the middle third), ring and pinky stay 12 cm off."""
    contact = contact or (T // 3, 2 * T // 3)
    center = np.array([0.0, 0.0, 0.5])
    pts = np.repeat((center + 0.03 * _ball(seed=seed))[None, None], T, axis=0).astype(np.float32)  # (T, 1, 128, 3)
    bowl = pts + np.array([0.15, 0.0, 0.0], np.float32)
    points = np.concatenate([pts, bowl], axis=1)  # (T, 2, 128, 3): ball (target), bowl
    joints = np.zeros((T, 21, 3), np.float32)
    touch = np.zeros(T, bool)
    touch[contact[0] : contact[1]] = True
    joints[:, 0] = center + [0.0, 0.12, 0.0]
    for f in range(5):
        d = np.array([np.cos(1.0 + f * 0.5), -np.sin(1.0 + f * 0.5), 0.0])
        r = np.where(touch & (f < 3), 0.036, 0.09 if f < 3 else 0.15)
        for j in range(4):  # joints along a line from the wrist towards the tip
            tip = center + d * r[:, None]
            joints[:, 1 + 4 * f + j] = joints[:, 0] + (tip - joints[:, 0]) * (j + 1) / 4
    keypoints = joints[:, [0, 4, 8, 12, 16, 20]]
    valid = np.ones(T, bool)
    with store.writer(KeySpec(stage="hand_track", version="test", params={"seed": seed}, inputs={"source": source_key}), episode) as w:
        w.write_array("joints", joints)
        w.write_array("keypoints", keypoints)
        w.write_array("joints_cam", joints)
        w.write_array("valid", valid)
        w.attrs.update({"hand_model": "skeleton", "handedness": "right"})
        hand_key = w.key
    with store.writer(KeySpec(stage="depth_lift", version="test", params={"seed": seed}, inputs={"source": source_key}), episode) as w:
        w.write_array("points", points)
        w.write_array("valid", np.ones((T, 2), bool))
        w.attrs.update({"names": ["ball", "bowl"]})
        obj_key = w.key
    return hand_key, obj_key


def build_store(tmp_path, episodes=("ep0", "ep1"), n_frames=30, size=(64, 48), proposal=None):
    """A store with ingested episodes, upstream artifacts and one contact proposal each (stage defaults
    updated with `proposal`). Returns (store, {episode: proposal key})."""
    videos = tmp_path / "videos"
    for i, ep in enumerate(episodes):
        make_episode(videos, name=ep, n_frames=n_frames, size=size, seed=i)
    store = Store(tmp_path / "store")
    sources = ingest_folder(store, videos)
    proposals = {}
    for i, ep in enumerate(episodes):
        hand, obj = write_upstream(store, ep, sources[ep], n_frames, seed=i)
        proposals[ep] = run_stage(store, "contact_annotate", {"mode": "auto", **(proposal or {})}, inputs={"objects": obj, "hand": hand, "source": sources[ep]}, episode=ep)
    return store, proposals


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build_store(tmp_path_factory.mktemp("annot"))


# --- the stage -------------------------------------------------------------------------------------


def test_auto_proposal_finds_the_grasp(built):
    store, props = built
    art = store.open("contact_annotate", props["ep0"])
    c = art.array("contacts")
    assert c.shape == (30, 5) and c.dtype == np.uint8
    assert art.attrs["origin"] == "auto" and art.attrs["target"] == "ball"
    truth = np.zeros((30, 5), np.uint8)
    truth[10:20, :3] = 1
    np.testing.assert_array_equal(c, truth)
    assert art.has("distance")


def test_manual_labels_are_a_new_artifact_derived_from_the_proposal(built):
    store, props = built
    prop = store.open("contact_annotate", props["ep0"])
    labels = {"index": [[3, 9]], "thumb": [[12, 14]]}
    params = {"mode": "manual", "labels": labels, "proposal": props["ep0"]}
    key = run_stage(store, "contact_annotate", params, inputs=dict(prop.spec.inputs), episode="ep0")
    assert key != props["ep0"] and store.exists("contact_annotate", props["ep0"])
    art = store.open("contact_annotate", key)
    assert art.attrs["origin"] == "manual"
    assert art.manifest.derived["proposal"] == props["ep0"]
    assert art.manifest.derived["labels_digest"] == C.labels_digest(labels)
    assert art.manifest.derived["labels_digest"].startswith("sha256:")  # not mistaken for a key by gc/lineage
    assert art.spec.params["labels"]["index"] == [[3, 9]]  # rebuildable from the manifest alone
    expected = np.zeros((30, 5), np.uint8)
    expected[3:9, 1] = 1
    expected[12:14, 0] = 1
    np.testing.assert_array_equal(art.array("contacts"), expected)
    # same labels written differently: same key
    same = {"index": [[3, 6], [6, 9]], "thumb": [[12, 14]]}
    assert run_stage(store, "contact_annotate", {**params, "labels": same}, inputs=dict(prop.spec.inputs), episode="ep0") == key


def test_labels_past_the_end_fail_naming_the_interval(built):
    store, props = built
    prop = store.open("contact_annotate", props["ep1"])
    with pytest.raises(DppipeError, match=r"index interval \[20, 99\) runs past the episode's 30 frames"):
        run_stage(store, "contact_annotate", {"mode": "manual", "labels": {"index": [[20, 99]]}},
                  inputs=dict(prop.spec.inputs), episode="ep1")


def test_unknown_target_names_the_objects(built):
    store, props = built
    prop = store.open("contact_annotate", props["ep1"])
    with pytest.raises(DppipeError, match="target 'cup' is not an object here; objects: ball, bowl"):
        run_stage(store, "contact_annotate", {"target": "cup"}, inputs=dict(prop.spec.inputs), episode="ep1")


def test_params_are_checked_before_anything_runs():
    from dppipe.manifest import parse
    from stages.contact_annotate import Params

    with pytest.raises(ConfigError, match=r"mode 'manual' needs 'labels'"):
        parse(Params, {"mode": "manual"}, "params")
    with pytest.raises(ConfigError, match=r"off_m \(0.01\) must be >= on_m \(0.03\)"):
        parse(Params, {"off_m": 0.01}, "params")
    with pytest.raises(ConfigError, match="mode 'auto' takes no 'labels' or 'proposal'"):
        parse(Params, {"labels": {"index": [[0, 2]]}}, "params")
    with pytest.raises(ConfigError, match=r"unknown key 'thresh'; valid keys: ") as err:
        parse(Params, {"thresh": 0.1}, "params")
    listed = str(err.value).split("valid keys: ", 1)[1].split(", ")
    assert listed == sorted(Params.model_fields) and {"on_m", "off_m", "mode", "labels"} <= set(listed)
    p = parse(Params, {"mode": "import", "labels": {"index": [[5, 8], [0, 5]]}}, "params")
    assert p.labels["index"] == [(0, 8)] and p.labels["thumb"] == []


# --- the data side -----------------------------------------------------------------------------------


def test_annotator_lists_states_and_loads_an_episode(tmp_path):
    store, props = build_store(tmp_path, episodes=("a", "b"), n_frames=12, proposal={"grasp_min_frames": 3})
    ann = Annotator(store)
    assert [(e["episode"], e["state"]) for e in ann.episodes()] == [("a", "proposed"), ("b", "proposed")]
    desc, ov = ann.load("a")
    assert desc["n_frames"] == 12 and desc["video"] and (desc["width"], desc["height"]) == (64, 48)
    assert desc["overlay"] == {"joints": 21, "objects": 2, "points": 128}
    assert len(ov) == 12 * (21 + 2 * 128) * 2 * 2
    px = np.frombuffer(ov, "<i2")[: 12 * 21 * 2].reshape(12, 21, 2)
    assert (px[:, 0] == [32, 24 + round(0.8 * 64 * 0.12 / 0.5)]).all()  # the wrist, projected with K
    assert desc["next"] == "b"
    jpg = ann.frame("a", 0)
    assert jpg[:2] == b"\xff\xd8"
    assert ann.frame("a", 12) is None
    key = ann.save("a", {"index": [[2, 5]]})
    assert [(e["episode"], e["state"]) for e in ann.episodes()] == [("a", "reviewed"), ("b", "proposed")]
    assert ann.entry("a").labels_key == key
    assert store.get_ref("contacts/a") == ("contact_annotate", key)  # kept from gc
    assert current_labels(store, props) == {"a": key, "b": props["b"]}
    # a new proposal over the same inputs (other thresholds) still shows the person's labels
    prop = store.open("contact_annotate", props["a"])
    other = run_stage(store, "contact_annotate", {"on_m": 0.01, "off_m": 0.02}, inputs=dict(prop.spec.inputs), episode="a")
    ann2 = Annotator(store, {"a": other})
    assert ann2.episodes()[0]["state"] == "reviewed" and ann2.entry("a").labels_key == key
    assert ann.labels("a")[2:5, 1].all() and ann.labels("a").sum() == 3
    with pytest.raises(ConfigError, match="no episode 'zz' with a contact proposal .*; episodes: a, b"):
        ann.entry("zz")


def test_a_review_handed_in_as_the_proposal_resolves_to_the_auto_one(tmp_path):
    """A pipeline step with `prefer_ref: contacts/{episode}` plans a person's review in place of the auto
    step, and `dppipe annotate-contacts` hands those keys on: the annotator still shows (and derives new
    reviews from) the automatic proposal, with the person's labels as the newest review."""
    store, props = build_store(tmp_path, episodes=("a",), n_frames=12, proposal={"grasp_min_frames": 3})
    first = Annotator(store).save("a", {"index": [[2, 5]]})
    ann = Annotator(store, {"a": first})
    e = ann.entry("a")
    assert e.proposal == props["a"] and e.state == "reviewed" and e.labels_key == first
    second = ann.save("a", {"index": [[2, 7]]})
    assert store.manifest("contact_annotate", second).derived["proposal"] == props["a"]
    assert Annotator(store, {"a": second}).entry("a").labels_key == second


def test_export_then_import_round_trips(tmp_path):
    store, props = build_store(tmp_path, episodes=("a",), n_frames=36)
    out = export_labels(store, None, tmp_path / "labels.csv")
    back = C.read_intervals(out)
    assert back["a"][0]["index"] == [(12, 24)] and back["a"][0]["ring"] == []
    (tmp_path / "mine.json").write_text(json.dumps(
        {"format": "dppipe.contacts/1", "episodes": {"a": {"n_frames": 36, "intervals": {"middle": [[1, 4]]}}}}))
    keys = import_labels(store, props, tmp_path / "mine.json")
    art = store.open("contact_annotate", keys["a"])
    assert art.attrs["origin"] == "import" and art.manifest.derived["proposal"] == props["a"]
    assert art.array("contacts")[1:4, 2].all() and art.array("contacts").sum() == 3
    assert Annotator(store).episodes()[0]["state"] == "reviewed"
    # the same through dppipe.contacts (what the CLI calls), with the JSON format: the import now shows
    js = C.export_labels(store, props, tmp_path / "now.json")
    assert C.read_intervals(js)["a"] == ({**{f: [] for f in C.FINGERS}, "middle": [(1, 4)]}, 36)
    (tmp_path / "other.csv").write_text("episode,finger,start,stop\nnope,index,1,2\n")
    with pytest.raises(ConfigError, match=r"episode\(s\) \['nope'\] have no contact proposal"):
        import_labels(store, None, tmp_path / "other.csv")


# --- HTTP API ----------------------------------------------------------------------------------------


def _serving(tmp_path):
    store, props = build_store(tmp_path, episodes=("ep0", "ep 1"), n_frames=12, proposal={"grasp_min_frames": 3})
    srv = make_server(store)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    return srv, store, props


@pytest.fixture()
def server(tmp_path):
    srv, store, props = _serving(tmp_path)
    yield srv, store, props
    srv.shutdown()
    srv.server_close()


@pytest.fixture(scope="module")
def ro_server(tmp_path_factory):
    """One server for the tests that only read."""
    srv, store, props = _serving(tmp_path_factory.mktemp("ro"))
    yield srv, store, props
    srv.shutdown()
    srv.server_close()


def _req(srv, method, path, body=None, headers=None, token=True):
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=30)
    hdrs = {"Host": f"127.0.0.1:{srv.port}", **(headers or {})}
    if method == "POST" and token:  # what the page sends with every write
        hdrs.setdefault("X-Dppipe-Token", srv.token)
    conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
    for k, v in hdrs.items():
        conn.putheader(k, v)
    data = body.encode() if isinstance(body, str) else body
    if data is not None:
        conn.putheader("Content-Length", str(len(data)))
    conn.endheaders(data)
    r = conn.getresponse()
    out = r.status, r.getheader("Content-Type"), r.read()
    conn.close()
    return out


def test_server_binds_loopback_and_serves_the_page(ro_server):
    srv, _, _ = ro_server
    assert srv.server_address[0] == "127.0.0.1" and srv.url == f"http://127.0.0.1:{srv.port}/"
    st, ct, body = _req(srv, "GET", "/")
    assert st == 200 and ct.startswith("text/html") and b"/static/app.js" in body
    assert _req(srv, "GET", "/static/app.js")[0] == 200
    assert _req(srv, "GET", "/static/style.css")[0] == 200


def test_api_lists_loads_and_saves(server):
    srv, store, props = server
    st, _, body = _req(srv, "GET", "/api/episodes")
    assert st == 200
    assert [(e["episode"], e["state"]) for e in json.loads(body)["episodes"]] == [("ep 1", "proposed"), ("ep0", "proposed")]
    st, _, body = _req(srv, "GET", "/api/episodes/ep%201")
    desc = json.loads(body)
    assert st == 200 and desc["episode"] == "ep 1" and desc["n_frames"] == 12 and desc["labels"]["index"] == [[4, 8]]
    st, ct, ov = _req(srv, "GET", "/api/episodes/ep%201/overlay.bin")
    assert st == 200 and ct == "application/octet-stream" and len(ov) == 12 * (21 + 256) * 4
    st, ct, jpg = _req(srv, "GET", "/api/episodes/ep0/frames/3.jpg")
    assert st == 200 and ct == "image/jpeg" and jpg[:2] == b"\xff\xd8"
    assert _req(srv, "GET", "/api/episodes/ep0/frames/12.jpg")[0] == 404
    payload = json.dumps({"intervals": {"index": [[1, 3]]}})
    st, _, body = _req(srv, "POST", "/api/episodes/ep0/labels", payload, {"Content-Type": "application/json"})
    out = json.loads(body)
    assert st == 200 and out["state"] == "reviewed" and out["next"] == "ep 1"
    art = store.open("contact_annotate", out["key"])
    assert art.attrs["origin"] == "manual" and art.manifest.derived["proposal"] == props["ep0"]
    assert art.array("contacts")[1:3, 1].all() and art.array("contacts").sum() == 2
    st, _, body = _req(srv, "GET", "/api/episodes/ep0")
    assert json.loads(body)["labels"]["index"] == [[1, 3]] and json.loads(body)["state"] == "reviewed"


@pytest.mark.parametrize(
    "path",
    [
        "/../../../../etc/passwd",
        "/static/../../../../etc/passwd",
        "/static/%2e%2e/%2e%2e/etc/passwd",
        "/static/..%2f..%2fserver.py",
        "/static/data.py",
        "/api/episodes/..%2F..%2Fetc%2Fpasswd",
        "/api/episodes/../../etc/passwd/frames/0.jpg",
        "/api/episodes/ep0/frames/..%2F..%2Fmanifest.json",
        "/api/episodes/ep0/../../../manifest.json",
        "//etc/passwd",
        "/index.html",
        "/contact_annotate",
    ],
)
def test_nothing_outside_the_routes_is_served(ro_server, path):
    srv, _, _ = ro_server
    st, _, body = _req(srv, "GET", path)
    assert 400 <= st < 500, (path, st)
    assert b"root:" not in body


def test_bad_requests_get_4xx(server):
    srv, _, _ = server
    assert _req(srv, "GET", "/api/episodes", headers={"Host": "evil.example:80"})[0] == 403
    assert _req(srv, "GET", "/api/episodes/nope")[0] == 404
    assert _req(srv, "POST", "/api/episodes/ep0/labels", "intervals=1", {"Content-Type": "application/x-www-form-urlencoded"})[0] == 415
    assert _req(srv, "POST", "/api/episodes/ep0/labels", "{not json", {"Content-Type": "application/json"})[0] == 400
    st, _, body = _req(srv, "POST", "/api/episodes/ep0/labels", json.dumps({"intervals": {"index": [[5, 99]]}}),
                       {"Content-Type": "application/json"})
    assert st == 422 and b"runs past the episode's 12 frames" in body
    st, _, body = _req(srv, "POST", "/api/episodes/ep0/labels", json.dumps({"intervals": {"toe": [[1, 2]]}}),
                       {"Content-Type": "application/json"})
    assert st == 422 and b"unknown finger" in body
    assert _req(srv, "POST", "/api/episodes/nope/labels", json.dumps({"intervals": {}}), {"Content-Type": "application/json"})[0] == 404
    assert _req(srv, "PUT", "/api/episodes/ep0/labels", "{}", {"Content-Type": "application/json"})[0] == 405
    assert _req(srv, "BREW", "/")[0] == 405


# --- in a pipeline -----------------------------------------------------------------------------------


def test_contact_step_in_a_pipeline_plans_runs_and_hits(tmp_path):
    import yaml

    from dppipe.manifest import Frozen, load_pipeline
    from dppipe.run import Runner, plan
    from dppipe.stage import ArraySpec, Outputs, Slot, Stage, register, unregister

    class _P(Frozen):
        pass

    def arrays(ctx):  # the same hand and ball as write_upstream, for this episode's length
        T = int(ctx.inputs["source"].attrs["n_frames"])
        scratch = Store(tmp_path / f"scratch-{ctx.episode}")
        hand, obj = write_upstream(scratch, ctx.episode, "0" * 64, T)
        return scratch.open("hand_track", hand), scratch.open("depth_lift", obj)

    class Hand(Stage):
        name, version, Params, mode = "t_ca_hand", "1", _P, "episode"
        slots = {"source": Slot(default="ingest")}

        def outputs(self, p):
            return {"keypoints": ArraySpec("float32", ("T", 6, 3)), "joints_cam": ArraySpec("float32", ("T", 21, 3)),
                    "valid": ArraySpec("bool", ("T",))}

        def run(self, ctx):
            h, _ = arrays(ctx)
            return Outputs(arrays={n: np.asarray(h.array(n)) for n in ("keypoints", "joints_cam", "valid")})

    class Objects(Stage):
        name, version, Params, mode = "t_ca_objects", "1", _P, "episode"
        slots = {"source": Slot(default="ingest")}

        def outputs(self, p):
            return {"points": ArraySpec("float32", ("T", "K", 128, 3)), "valid": ArraySpec("bool", ("T", "K"))}

        def run(self, ctx):
            _, o = arrays(ctx)
            return Outputs(arrays={n: np.asarray(o.array(n)) for n in ("points", "valid")}, attrs={"names": ["ball", "bowl"]})

    register(Hand)
    register(Objects)
    try:
        for i in range(2):
            make_episode(tmp_path / "videos", name=f"ep{i}", n_frames=15, size=(32, 24), seed=i)
        (tmp_path / "p.yaml").write_text(yaml.safe_dump({"name": "c", "steps": [
            {"stage": "ingest"}, {"stage": "t_ca_hand"}, {"stage": "t_ca_objects"},
            {"stage": "contact_annotate", "params": {"mode": "auto", "grasp_min_frames": 3},
             "inputs": {"hand": "t_ca_hand", "objects": "t_ca_objects"}},
        ]}))
        pipe, _ = load_pipeline(tmp_path / "p.yaml")
        store = Store(tmp_path / "cache")
        first = Runner(store).run(plan(pipe, store, tmp_path / "videos"))
        assert first.ok, [e.line() for e in first.failed]
        again = Runner(store).run(plan(pipe, store, tmp_path / "videos"))
        assert {e.kind for e in again.events if e.step == "contact_annotate"} == {"HIT"}
        props = {ep: k for (step, ep), k in first.keys.items() if step == "contact_annotate"}
        assert sorted(props) == ["ep0", "ep1"]
        art = store.open("contact_annotate", props["ep0"])
        assert set(art.spec.inputs) == {"hand", "objects", "source"}  # the optional video slot found ingest
        assert art.array("contacts")[5:10, :3].all() and art.array("contacts").sum() == 15
        assert [e["episode"] for e in Annotator(store, props).episodes()] == ["ep0", "ep1"]
    finally:
        unregister("t_ca_hand")
        unregister("t_ca_objects")


def test_serve_prints_its_url_and_stops_on_interrupt(tmp_path, capsys, monkeypatch):
    from dppipe.annotate import server as S

    store, _ = build_store(tmp_path, episodes=("a",), n_frames=6, proposal={"grasp_min_frames": 3})

    def interrupt(self, poll_interval=0.5):
        raise KeyboardInterrupt

    monkeypatch.setattr(S.AnnotatorServer, "serve_forever", interrupt)
    S.serve(store, None, port=0)
    out, err = capsys.readouterr()
    assert out.startswith("http://127.0.0.1:") and out.strip().endswith("/")
    assert "annotating 1 episode(s)" in err


# --- the server under hostile clients ------------------------------------------------------------------


def _raw(srv, data: bytes, wait_s: float = 2.0) -> bytes:
    import socket

    with socket.create_connection(("127.0.0.1", srv.port), timeout=wait_s) as sk:
        sk.sendall(data)
        out = b""
        try:
            while True:
                chunk = sk.recv(65536)
                if not chunk:
                    break
                out += chunk
        except socket.timeout:
            pass
    return out


def test_a_refused_request_cannot_smuggle_a_save_in_its_body(server):
    srv, store, props = server
    before = store.refs()
    save = json.dumps({"intervals": {"index": [[0, 2]]}})
    inner = (f"POST /api/episodes/ep0/labels HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n"
             f"Content-Type: application/json\r\nX-Dppipe-Token: {srv.token}\r\n"
             f"Content-Length: {len(save)}\r\n\r\n{save}").encode()
    outer = (f"POST /api/episodes/ep0/labels HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n"
             f"Content-Type: text/plain\r\nContent-Length: {len(inner)}\r\n\r\n").encode() + inner
    out = _raw(srv, outer)
    assert out.startswith(b"HTTP/1.1 415") and out.count(b"HTTP/1.1 ") == 1, out[:300]
    assert b"Connection: close" in out
    st, _, body = _req(srv, "GET", "/api/episodes/ep0")
    assert json.loads(body)["state"] != "reviewed"  # nothing was saved
    assert store.refs() == before  # no ref moved (the demo's prefer_ref trains on refs/contacts/<episode>)


def test_writes_need_the_pages_token_and_this_origin(server):
    srv, _, _ = server
    payload = json.dumps({"intervals": {"index": [[1, 3]]}})
    json_h = {"Content-Type": "application/json"}
    st, _, body = _req(srv, "POST", "/api/episodes/ep0/labels", payload, json_h, token=False)
    assert st == 403 and "X-Dppipe-Token" in json.loads(body)["error"]
    st, _, _ = _req(srv, "POST", "/api/episodes/ep0/labels", payload, {**json_h, "X-Dppipe-Token": "guess"})
    assert st == 403
    st, _, body = _req(srv, "POST", "/api/episodes/ep0/labels", payload, {**json_h, "Origin": "http://evil.example"})
    assert st == 403 and "cross-site" in json.loads(body)["error"]
    st, _, _ = _req(srv, "POST", "/api/episodes/ep0/labels", payload, {**json_h, "Sec-Fetch-Site": "cross-site"})
    assert st == 403
    st, _, page = _req(srv, "GET", "/")
    assert st == 200 and f'name="dppipe-token" content="{srv.token}"'.encode() in page
    st, _, _ = _req(srv, "POST", "/api/episodes/ep0/labels", payload,
                    {**json_h, "Origin": f"http://127.0.0.1:{srv.port}", "Sec-Fetch-Site": "same-origin"})
    assert st == 200


def test_deep_json_and_stalled_clients_are_refused(server):
    import time

    srv, _, _ = server
    deep = "[" * 5000 + "]" * 5000
    st, _, body = _req(srv, "POST", "/api/episodes/ep0/labels", deep, {"Content-Type": "application/json"})
    assert st == 400 and "deeper" in json.loads(body)["error"]
    from dppipe.annotate import server as S

    old, S.Handler.timeout = S.Handler.timeout, 0.5
    try:
        t0 = time.perf_counter()
        head = (f"POST /api/episodes/ep0/labels HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n"
                f"Content-Type: application/json\r\nX-Dppipe-Token: {srv.token}\r\nContent-Length: 100\r\n\r\n{{")
        out = _raw(srv, head.encode(), wait_s=5.0)  # 1 of 100 bytes, then silence: the server hangs up
        assert time.perf_counter() - t0 < 4.0 and b"200 OK" not in out
    finally:
        S.Handler.timeout = old
    assert _req(srv, "GET", "/api/episodes")[0] == 200  # and still serves everyone else
