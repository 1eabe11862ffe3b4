"""The annotator's data side: episodes, their labels and overlays, read from and written to one store.

No HTTP here (`server.py` serves this). Every label set is a `contact_annotate` artifact:

- a proposal (`origin: auto`), computed by the stage in mode auto;
- reviews (`origin: manual` from the annotator, `origin: import` from a file): new artifacts written by
  `run_stage(store, "contact_annotate", {"mode": "manual", "labels": ..., "proposal": KEY}, inputs=the
  proposal's inputs)`, so the proposal stays and `derived.proposal` links the two.

An episode is *reviewed* when a manual or import artifact derived from its proposal (or labelling the
same inputs) exists, otherwise *proposed*. The labels shown are the newest review's, or the proposal's.
Each save also points the ref `contacts/<episode>` at the review, so `gc` never drops a person's work.
"""

from __future__ import annotations

import dataclasses
import re
import threading
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from dppipe import contacts as C
from dppipe.errors import ConfigError, StoreError

STAGE = "contact_annotate"

Progress = Callable[[float, str], None]


@dataclasses.dataclass
class EpisodeEntry:
    episode: str
    proposal: str  # key of the auto artifact
    reviews: list[tuple[str, str, str]] = dataclasses.field(default_factory=list)  # (ended, key, origin), oldest first

    @property
    def state(self) -> str:
        return "reviewed" if self.reviews else "proposed"

    @property
    def labels_key(self) -> str:
        return self.reviews[-1][1] if self.reviews else self.proposal


def _project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) pixels; NaN where invalid or behind the camera."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = K[0, 0] * p[..., 0] / z + K[0, 2]
        v = K[1, 1] * p[..., 1] / z + K[1, 2]
    uv = np.stack([u, v], axis=-1)
    bad = ~(np.isfinite(z) & (z > 1e-6))
    uv[bad] = np.nan
    return uv


def _to_cam(points_world: np.ndarray, T_world_from_cam: np.ndarray) -> np.ndarray:
    """(T, ..., 3) world points -> camera frame, with one 4x4 per frame (or one for all)."""
    T_wc = np.asarray(T_world_from_cam, dtype=np.float64)
    n = points_world.shape[0]
    if T_wc.ndim == 2:
        T_wc = np.broadcast_to(T_wc, (n, 4, 4))
    T_cw = np.linalg.inv(T_wc)  # (T, 4, 4)
    shape = points_world.shape
    flat = points_world.reshape(n, -1, 3).astype(np.float64)  # (T, M, 3)
    out = np.einsum("tij,tmj->tmi", T_cw[:, :3, :3], flat) + T_cw[:, None, :3, 3]
    return out.reshape(shape)


NO_PIXEL = -32768
"""int16 marker for a point that is not drawn (invalid, NaN or behind the camera)."""


def overlay_bytes(uv: np.ndarray) -> bytes:
    """(..., 2) float pixels -> little-endian int16 bytes, NO_PIXEL where not finite."""
    a = np.asarray(uv, dtype=np.float64)
    good = np.isfinite(a).all(-1, keepdims=True)
    a = np.where(good, np.clip(np.round(a), -32767, 32767), NO_PIXEL)
    return a.astype("<i2").tobytes()


def review_ref(episode: str) -> str:
    """The ref naming an episode's newest reviewed labels: `contacts/<episode>` (unsafe characters as _)."""
    return "contacts/" + re.sub(r"[^A-Za-z0-9._=-]", "_", episode).lstrip(".")


def current_labels(store, proposals: Mapping[str, str]) -> dict[str, str]:
    """{episode: key of the labels to train on}: the newest review derived from each proposal, else the
    proposal itself. For a planner that wants reviewed labels in place of the pipeline's auto step."""
    return {ep: e.labels_key for ep, e in Annotator(store, proposals)._entries.items()}


class FrameCache:
    """JPEG bytes of one episode's frames, decoded once in a background thread; readers wait per frame."""

    def __init__(self, source, quality: int = 80):
        self.n = source.n_frames
        self.jpegs: list[bytes | None] = [None] * self.n
        self.done = False
        self.error: str | None = None
        self._cv = threading.Condition()
        self._thread = threading.Thread(target=self._decode, args=(source, quality), daemon=True)
        self._thread.start()

    def _decode(self, source, quality: int) -> None:
        import cv2

        try:
            for i, rgb in source.frames("left"):
                ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
                with self._cv:
                    if ok and 0 <= i < self.n:
                        self.jpegs[i] = buf.tobytes()
                    self._cv.notify_all()
        except Exception as exc:  # a broken video: frames stay missing, the reason is kept
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            with self._cv:
                self.done = True
                self._cv.notify_all()

    def get(self, i: int, timeout: float = 30.0) -> bytes | None:
        """The JPEG of frame i, or None if it does not decode (or decoding takes longer than `timeout`)."""
        if not 0 <= i < self.n:
            return None
        with self._cv:
            self._cv.wait_for(lambda: self.jpegs[i] is not None or self.done, timeout=timeout)
            return self.jpegs[i]


class Annotator:
    """Episodes with a contact proposal in `store`, their labels, overlays and frames; saving reviews."""

    def __init__(self, store, proposals: Mapping[str, str] | None = None, jpeg_quality: int = 80):
        """`proposals` maps episode -> auto artifact key (a review's key stands for the proposal it was derived
        from, else the newest one over the same inputs); default: every auto artifact in the store (the
        newest per episode)."""
        self.store = store
        self.jpeg_quality = jpeg_quality
        self._lock = threading.RLock()
        self._fixed = dict(proposals) if proposals is not None else None
        self._entries: dict[str, EpisodeEntry] = {}
        self._frames: dict[str, FrameCache] = {}
        self._frame_order: list[str] = []
        self.refresh()

    # --- listing -----------------------------------------------------------------------------------
    def refresh(self) -> None:
        """Re-read which proposals and reviews the store holds.

        A review belongs to a proposal when it was derived from it, or when it labels the same inputs
        (the same hand, objects and video): a person's labels outlive a change of the proposal's
        thresholds."""
        from dppipe.manifest import canonical_json

        autos: dict[str, list[tuple[str, str]]] = {}
        inputs_of: dict[str, str] = {}
        auto_by_inputs: dict[str, list[tuple[str, str]]] = {}
        by_proposal: dict[str, list[tuple[str, str, str]]] = {}
        by_inputs: dict[str, list[tuple[str, str, str]]] = {}
        for _, key in self.store.iter_keys(STAGE):
            if not self.store.exists(STAGE, key):
                continue
            m = self.store.manifest(STAGE, key)
            origin = m.attrs.get("origin")
            inputs = canonical_json(m.spec.inputs)
            if origin == "auto":
                autos.setdefault(m.episode or "", []).append((m.ended or "", key))
                auto_by_inputs.setdefault(inputs, []).append((m.ended or "", key))
                inputs_of[key] = inputs
            elif origin in ("manual", "import"):
                item = (m.ended or "", key, origin)
                by_inputs.setdefault(inputs, []).append(item)
                if m.derived.get("proposal"):
                    by_proposal.setdefault(m.derived["proposal"], []).append(item)
        if self._fixed is not None:
            chosen = dict(self._fixed)
            for ep, key in chosen.items():
                if not self.store.exists(STAGE, key):
                    raise StoreError(f"episode '{ep}': no contact_annotate artifact {key[:12]} in {self.store.url}")
                # a review given in place of the proposal (a step that prefers `contacts/<episode>`): the
                # proposal it was derived from, else the newest one over the same inputs
                m = self.store.manifest(STAGE, key)
                if m.attrs.get("origin") != "auto":
                    up = m.derived.get("proposal")
                    same = auto_by_inputs.get(canonical_json(m.spec.inputs))
                    key = chosen[ep] = up if up in inputs_of else (max(same)[1] if same else key)
                inputs_of.setdefault(key, canonical_json(self.store.manifest(STAGE, key).spec.inputs))
        else:
            chosen = {ep: max(found)[1] for ep, found in autos.items() if ep}
        entries = {}
        for ep, key in sorted(chosen.items()):
            found = {item[1]: item for item in by_proposal.get(key, []) + by_inputs.get(inputs_of[key], [])}
            entries[ep] = EpisodeEntry(ep, key, sorted(found.values()))
        with self._lock:
            self._entries = entries

    def episodes(self) -> list[dict[str, Any]]:
        with self._lock:
            return [
                {"episode": e.episode, "state": e.state, "proposal": e.proposal, "labels": e.labels_key}
                for e in self._entries.values()
            ]

    def entry(self, episode: str) -> EpisodeEntry:
        with self._lock:
            try:
                return self._entries[episode]
            except KeyError:
                known = ", ".join(self._entries) or "none"
                raise ConfigError(f"no episode '{episode}' with a contact proposal in {self.store.url}; episodes: {known}") from None

    def next_episode(self, episode: str) -> str | None:
        with self._lock:
            names = list(self._entries)
        if episode not in names:
            return None
        rest = names[names.index(episode) + 1 :] + names[: names.index(episode)]
        for ep in rest:  # the next one still to review, else simply the next one
            if self._entries[ep].state == "proposed":
                return ep
        return rest[0] if rest else None

    # --- one episode -------------------------------------------------------------------------------
    def _artifacts(self, entry: EpisodeEntry):
        prop = self.store.open(STAGE, entry.proposal)
        inputs = prop.spec.inputs
        hand = self._open_input(inputs.get("hand"))
        objects = self._open_input(inputs.get("objects"))
        source = self._open_input(inputs.get("source"))
        if source is None and hand is not None:
            source = self._open_input(hand.spec.inputs.get("source"))
        return prop, hand, objects, source

    def _open_input(self, key):
        if not key or isinstance(key, list):
            return None
        try:
            return self.store.open(self.store.find(key), key)
        except StoreError:
            return None

    def labels(self, episode: str) -> np.ndarray:
        """The (T, 5) labels shown for `episode`: its newest review, else the proposal."""
        entry = self.entry(episode)
        return np.asarray(self.store.open(STAGE, entry.labels_key).array("contacts"))

    def load(self, episode: str) -> tuple[dict[str, Any], bytes]:
        """(JSON-able description of the episode, overlay bytes: int16 pixels, hand then objects)."""
        entry = self.entry(episode)
        prop, hand, objects, source = self._artifacts(entry)
        proposal = np.asarray(prop.array("contacts"))
        shown = proposal if entry.labels_key == entry.proposal else np.asarray(self.store.open(STAGE, entry.labels_key).array("contacts"))
        T = int(proposal.shape[0])
        desc: dict[str, Any] = {
            "episode": episode,
            "state": entry.state,
            "proposal": entry.proposal,
            "labels_key": entry.labels_key,
            "n_frames": T,
            "fingers": list(C.FINGERS),
            "target": prop.attrs.get("target"),
            "names": list(objects.attrs.get("names", [])) if objects is not None else [],
            "labels": C.to_intervals(shown),
            "proposed": C.to_intervals(proposal),
            "next": self.next_episode(episode),
            "fps": 30.0,
            "width": None,
            "height": None,
            "video": False,
            "overlay": None,
        }
        parts: list[bytes] = []
        if source is not None:
            from dppipe.io.video import open_source

            src = open_source(source)
            w, h = src.size
            desc.update(fps=float(src.fps), width=int(w), height=int(h), video=True)
            self._start_frames(episode, src)
            K = src.K
            T_wc = src.T_world_from_cam
            ov: dict[str, Any] = {"joints": 0, "objects": 0, "points": 0}
            if hand is not None:
                if hand.has("joints_cam"):
                    joints_cam = np.asarray(hand.array("joints_cam"), dtype=np.float64)
                else:
                    name = "joints" if hand.has("joints") else "keypoints"
                    joints_cam = _to_cam(np.asarray(hand.array(name), dtype=np.float64), T_wc)
                if hand.has("valid"):
                    joints_cam[~np.asarray(hand.array("valid"), bool)] = np.nan
                if joints_cam.shape[0] == T:
                    parts.append(overlay_bytes(_project(joints_cam, K)))
                    ov["joints"] = int(joints_cam.shape[1])
            if objects is not None and objects.has("points"):
                pts = np.asarray(objects.array("points"), dtype=np.float64)  # (T, K, N, 3)
                if objects.has("valid"):
                    pts[~np.asarray(objects.array("valid"), bool)] = np.nan
                if pts.shape[0] == T:
                    parts.append(overlay_bytes(_project(_to_cam(pts, T_wc), K)))
                    ov["objects"], ov["points"] = int(pts.shape[1]), int(pts.shape[2])
            desc["overlay"] = ov
        return desc, b"".join(parts)

    def _start_frames(self, episode: str, src) -> None:
        with self._lock:
            if episode in self._frames:
                self._frame_order.remove(episode)
                self._frame_order.append(episode)
                return
            self._frames[episode] = FrameCache(src, self.jpeg_quality)
            self._frame_order.append(episode)
            while len(self._frame_order) > 3:  # keep a few episodes' frames in memory, not all
                self._frames.pop(self._frame_order.pop(0), None)

    def frame(self, episode: str, i: int) -> bytes | None:
        """JPEG bytes of frame i (decoding starts on `load`, or here), None if it does not exist."""
        self.entry(episode)
        with self._lock:
            cache = self._frames.get(episode)
        if cache is None:
            _, _, _, source = self._artifacts(self.entry(episode))
            if source is None:
                return None
            from dppipe.io.video import open_source

            self._start_frames(episode, open_source(source))
            with self._lock:
                cache = self._frames[episode]
        return cache.get(i)

    # --- writing reviews ---------------------------------------------------------------------------
    def save(self, episode: str, intervals: Mapping[str, Any], origin: str = "manual") -> str:
        """Write a new contact artifact with these labels, derived from the episode's proposal; its key."""
        from dppipe.run import run_stage

        if origin not in ("manual", "import"):
            raise ConfigError(f"origin must be 'manual' or 'import', got '{origin}'")
        entry = self.entry(episode)
        prop = self.store.open(STAGE, entry.proposal)
        labels = C.normalize_intervals(intervals, f"labels for episode '{episode}'")
        T = int(prop.manifest.arrays["contacts"].shape[0])
        C.from_intervals(labels, T, f"labels for episode '{episode}'")  # range check before anything runs
        params = {"mode": origin, "labels": {k: [list(r) for r in v] for k, v in labels.items()}, "proposal": entry.proposal}
        if prop.attrs.get("target"):
            params["target"] = prop.attrs["target"]
        key = run_stage(self.store, STAGE, params, inputs=dict(prop.spec.inputs), episode=episode)
        # a person's labels are never garbage: a ref keeps them (and, through `derived`, the proposal)
        self.store.set_ref(review_ref(episode), STAGE, key)
        self.refresh()
        return key


# --- import and export ---------------------------------------------------------------------------------


def export_labels(store, proposals: Mapping[str, str] | None, path: str | Path, episodes: list[str] | None = None) -> Path:
    """Write the shown labels (newest review, else proposal) of every episode (or `episodes`) to a .json or
    .csv interval file. `proposals`: episode -> auto key, or None for every proposal in the store."""
    ann = Annotator(store, proposals)
    names = [e["episode"] for e in ann.episodes()]
    if episodes is not None:
        missing = sorted(set(episodes) - set(names))
        if missing:
            raise ConfigError(f"no contact proposal for episode(s) {missing}; episodes: {', '.join(names) or 'none'}")
        names = [n for n in names if n in set(episodes)]
    return C.write_intervals(path, {ep: ann.labels(ep) for ep in names})


def import_labels(store, proposals: Mapping[str, str] | None, path: str | Path) -> dict[str, str]:
    """Read a .json or .csv interval file and write one `origin: import` artifact per episode in it,
    derived from that episode's proposal (`proposals`: episode -> auto key, or None for every proposal in
    the store). Returns {episode: new key}."""
    found = C.read_intervals(path)
    ann = Annotator(store, proposals)
    known = {e["episode"] for e in ann.episodes()}
    missing = sorted(set(found) - known)
    if missing:
        raise ConfigError(
            f"{path}: episode(s) {missing} have no contact proposal in {store.url}; run `dppipe annotate-contacts --auto` "
            f"first (episodes with one: {', '.join(sorted(known)) or 'none'})"
        )
    out = {}
    for ep, (intervals, n_frames) in sorted(found.items()):
        T = int(ann.labels(ep).shape[0])
        if n_frames is not None and n_frames != T:
            raise ConfigError(f"{path}: episode '{ep}' says n_frames {n_frames}, but it has {T} frames in the store")
        out[ep] = ann.save(ep, intervals, origin="import")
    return out
