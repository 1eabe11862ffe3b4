// dppipe contact annotator: one episode at a time, labels as a (T, 5) grid painted on a timeline.
"use strict";

const FINGER_COLORS = ["#ff8a3d", "#4aa3ff", "#5ad17a", "#d46cff", "#ffd23d"];
const NO_PIXEL = -32768;
// MediaPipe 21-joint bones: 0 wrist; 1-4 thumb; 5-8 index; 9-12 middle; 13-16 ring; 17-20 pinky.
const BONES21 = [];
for (let f = 0; f < 5; f++) {
  const base = 1 + 4 * f;
  BONES21.push([0, base, f], [base, base + 1, f], [base + 1, base + 2, f], [base + 2, base + 3, f]);
}
BONES21.push([5, 9, -1], [9, 13, -1], [13, 17, -1]);
const TIPS21 = [4, 8, 12, 16, 20];
const BONES6 = [[0, 1, 0], [0, 2, 1], [0, 3, 2], [0, 4, 3], [0, 5, 4]];
const TIPS6 = [1, 2, 3, 4, 5];

const ROW_H = 24, AXIS_H = 20;

const S = {
  episodes: [], ep: null, desc: null, T: 0, fingers: [],
  labels: null, proposed: null, saved: null,  // Uint8Array(T * 5), row-major (frame, finger)
  frame: 0, finger: 1, playing: false, lastTick: 0,
  images: [], loaded: 0, overlay: null, ov: null,
  undo: [], mark: null, drag: null, pendingSwitch: null,
  timing: {},  // ms since navigation: list fetched, episode described, first frame drawn
};

const $ = (id) => document.getElementById(id);
const view = $("view"), vctx = view.getContext("2d");
const tl = $("timeline"), tctx = tl.getContext("2d");

function status(msg, isError) {
  const el = $("status");
  el.textContent = msg || "";
  el.classList.toggle("error", !!isError);
}

function dirty() {
  if (!S.labels || !S.saved) return false;
  for (let i = 0; i < S.labels.length; i++) if (S.labels[i] !== S.saved[i]) return true;
  return false;
}

// --- labels <-> intervals ------------------------------------------------------------------------

function fromIntervals(iv, T) {
  const out = new Uint8Array(T * 5);
  S.fingers.forEach((name, f) => {
    for (const [s, e] of iv[name] || []) for (let t = s; t < Math.min(e, T); t++) out[t * 5 + f] = 1;
  });
  return out;
}

function toIntervals(lab, T) {
  const iv = {};
  S.fingers.forEach((name, f) => {
    const runs = [];
    let start = -1;
    for (let t = 0; t <= T; t++) {
      const on = t < T && lab[t * 5 + f] === 1;
      if (on && start < 0) start = t;
      if (!on && start >= 0) { runs.push([start, t]); start = -1; }
    }
    iv[name] = runs;
  });
  return iv;
}

// --- episode list --------------------------------------------------------------------------------

async function loadEpisodes() {
  const r = await fetch("/api/episodes");
  S.episodes = (await r.json()).episodes;
  S.timing.list = performance.now();
  renderList();
}

function renderList() {
  const ul = $("episode-list");
  ul.innerHTML = "";
  for (const e of S.episodes) {
    const li = document.createElement("li");
    li.dataset.episode = e.episode;
    if (e.episode === S.ep) li.classList.add("current");
    const name = document.createElement("span");
    name.textContent = e.episode;
    const badge = document.createElement("span");
    badge.className = "badge " + e.state;
    badge.textContent = e.state;
    li.append(name, badge);
    li.addEventListener("click", () => requestEpisode(e.episode));
    ul.append(li);
  }
}

function requestEpisode(ep) {
  if (ep === S.ep) return;
  if (dirty() && S.pendingSwitch !== ep) {
    S.pendingSwitch = ep;
    status("unsaved changes: Save, or click the episode again to discard them", true);
    return;
  }
  S.pendingSwitch = null;
  openEpisode(ep);
}

// --- one episode ---------------------------------------------------------------------------------

async function openEpisode(ep) {
  const t0 = performance.now();
  document.body.dataset.ready = "";
  S.playing = false;
  S.ep = ep;
  history.replaceState(null, "", "#" + encodeURIComponent(ep));
  const base = "/api/episodes/" + encodeURIComponent(ep);
  const [descR, ovR] = await Promise.all([fetch(base), fetch(base + "/overlay.bin")]);
  if (!descR.ok) { status("cannot open " + ep + ": " + (await descR.json()).error, true); return; }
  const desc = await descR.json();
  if (S.ep !== ep) return;  // another episode was opened meanwhile
  S.timing.desc = performance.now();
  S.desc = desc; S.T = desc.n_frames; S.fingers = desc.fingers;
  S.labels = fromIntervals(desc.labels, S.T);
  S.saved = S.labels.slice();
  S.proposed = fromIntervals(desc.proposed, S.T);
  S.overlay = ovR.ok ? new Int16Array(await ovR.arrayBuffer()) : null;
  S.ov = desc.overlay;
  S.frame = 0; S.undo = []; S.mark = null;
  view.width = desc.width || 640; view.height = desc.height || 360;
  $("ep-name").textContent = ep + (desc.target ? "  ·  target: " + desc.target : "");
  setState(desc.state);
  $("save").disabled = false; $("accept").disabled = false;
  renderList(); renderFingers(); resizeTimeline();
  status("");
  // frames: the first one first, then the rest in order (the browser keeps a few requests in flight)
  S.images = new Array(S.T); S.loaded = 0;
  const ready = () => {
    if (S.ep !== ep) return;
    draw();
    S.timing.ready = performance.now();
    document.body.dataset.ready = ep;
    document.body.dataset.loadMs = String(Math.round(performance.now() - t0));
  };
  if (!desc.video || S.T === 0) { ready(); return; }
  const img0 = loadFrame(ep, base, 0);
  img0.decode().catch(() => null).then(() => {
    ready();
    for (let i = 1; i < S.T; i++) loadFrame(ep, base, i);
  });
}

function loadFrame(ep, base, i) {
  const img = new Image();
  img.onload = () => {
    if (S.ep !== ep) return;
    S.loaded++;
    if (S.loaded === S.T) S.timing.allFrames = performance.now();
    document.body.dataset.framesLoaded = String(S.loaded);
    if (i === S.frame) drawView();
  };
  img.src = base + "/frames/" + i + ".jpg";
  S.images[i] = img;
  return img;
}

function setState(state) {
  const b = $("ep-state");
  b.textContent = state; b.className = "badge " + state;
}

function renderFingers() {
  const box = $("fingers");
  box.innerHTML = "";
  S.fingers.forEach((name, f) => {
    const b = document.createElement("button");
    b.textContent = (f + 1) + " " + name;
    b.style.borderBottom = "3px solid " + FINGER_COLORS[f];
    b.classList.toggle("active", f === S.finger);
    b.addEventListener("click", () => { S.finger = f; renderFingers(); drawTimeline(); });
    box.append(b);
  });
}

// --- drawing -------------------------------------------------------------------------------------

function draw() { drawView(); drawTimeline(); $("frame-info").textContent = S.frame + " / " + Math.max(0, S.T - 1); }

function pt(offset) {
  const x = S.overlay[offset], y = S.overlay[offset + 1];
  return x === NO_PIXEL ? null : [x, y];
}

function drawView() {
  const W = view.width, H = view.height;
  const img = S.images[S.frame];
  const shown = img && img.complete && img.naturalWidth;
  if (shown) vctx.drawImage(img, 0, 0, W, H);
  else { vctx.fillStyle = "#000"; vctx.fillRect(0, 0, W, H); }
  const notes = [];
  if (S.desc && S.desc.video && img && img.complete && !img.naturalWidth) notes.push("frame not decodable");
  if (!S.desc || !S.desc.video) notes.push("no video in the store for this episode");
  if (S.overlay && S.ov && S.ov.joints && S.overlay[(S.frame * S.ov.joints) * 2] === NO_PIXEL) notes.push("hand not tracked");
  if (notes.length) {
    vctx.font = Math.max(12, Math.round(H / 24)) + "px sans-serif";
    vctx.fillStyle = "rgba(255,255,255,0.85)";
    vctx.fillText(notes.join(" · "), 8, H - 10);
  }
  if (!S.overlay || !S.ov) return;
  const J = S.ov.joints, K = S.ov.objects, N = S.ov.points, t = S.frame;
  // object points: the target (first) brighter
  const objBase = S.T * J * 2;
  for (let k = 0; k < K; k++) {
    vctx.fillStyle = k === 0 ? "rgba(80,255,230,0.9)" : "rgba(200,200,200,0.6)";
    for (let n = 0; n < N; n++) {
      const p = pt(objBase + ((t * K + k) * N + n) * 2);
      if (p) vctx.fillRect(p[0] - 1, p[1] - 1, 3, 3);
    }
  }
  if (J === 0) return;
  const bones = J === 21 ? BONES21 : BONES6, tips = J === 21 ? TIPS21 : TIPS6;
  const at = (j) => pt((t * J + j) * 2);
  vctx.lineWidth = Math.max(1, W / 320);
  for (const [a, b, f] of bones) {
    const pa = at(a), pb = at(b);
    if (!pa || !pb) continue;
    vctx.strokeStyle = f < 0 ? "#ccc" : FINGER_COLORS[f];
    vctx.beginPath(); vctx.moveTo(pa[0], pa[1]); vctx.lineTo(pb[0], pb[1]); vctx.stroke();
  }
  const r = Math.max(2.5, W / 90);  // tip markers scale with the video, not the screen
  vctx.lineWidth = Math.max(1, W / 320);
  tips.forEach((j, f) => {
    const p = at(j);
    if (!p) return;
    const on = S.labels[t * 5 + f] === 1;
    vctx.beginPath(); vctx.arc(p[0], p[1], on ? r : 0.6 * r, 0, 2 * Math.PI);
    vctx.fillStyle = on ? FINGER_COLORS[f] : "rgba(0,0,0,0.6)";
    vctx.strokeStyle = FINGER_COLORS[f];
    vctx.fill(); vctx.stroke();
  });
}

function geometry() {
  const W = tl.width, labelW = 70;
  return { labelW, width: W - labelW, colW: (W - labelW) / Math.max(1, S.T), rowH: ROW_H, axisH: AXIS_H };
}

function resizeTimeline() {
  tl.width = Math.max(200, tl.clientWidth);
  tl.height = AXIS_H + 5 * ROW_H + 4;
  drawTimeline();
}

function drawTimeline() {
  const g = geometry();
  tctx.clearRect(0, 0, tl.width, tl.height);
  tctx.font = "11px sans-serif";
  tctx.fillStyle = "#8a8f98";
  const step = Math.max(1, Math.ceil(60 / g.colW / 10) * 10);
  for (let t = 0; t < S.T; t += step) tctx.fillText(String(t), g.labelW + t * g.colW, 13);
  S.fingers.forEach((name, f) => {
    const y = g.axisH + f * g.rowH;
    tctx.fillStyle = f === S.finger ? "#2f3a48" : (f % 2 ? "#24272c" : "#1f2226");
    tctx.fillRect(0, y, tl.width, g.rowH);
    tctx.fillStyle = FINGER_COLORS[f];
    tctx.fillText((f + 1) + " " + name, 4, y + 16);
    for (const [s, e] of runsOf(S.labels, f)) tctx.fillRect(g.labelW + s * g.colW, y + 3, (e - s) * g.colW, g.rowH - 9);
    tctx.fillStyle = "#9aa0a8";
    for (const [s, e] of runsOf(S.proposed, f)) tctx.fillRect(g.labelW + s * g.colW, y + g.rowH - 5, (e - s) * g.colW, 3);
  });
  if (S.mark !== null) {
    tctx.fillStyle = "#fff";
    tctx.fillRect(g.labelW + S.mark * g.colW, g.axisH - 4, Math.max(2, g.colW), 4);
  }
  const x = g.labelW + (S.frame + 0.5) * g.colW;
  tctx.strokeStyle = "#fff"; tctx.lineWidth = 1;
  tctx.beginPath(); tctx.moveTo(x, g.axisH - 4); tctx.lineTo(x, tl.height); tctx.stroke();
}

// Half-open [start, stop) runs of the frames where on(t) holds.
function runsWhere(on) {
  const runs = [];
  let s = -1;
  for (let t = 0; t <= S.T; t++) {
    const yes = t < S.T && on(t);
    if (yes && s < 0) s = t;
    if (!yes && s >= 0) { runs.push([s, t]); s = -1; }
  }
  return runs;
}

function runsOf(lab, f) { return runsWhere((t) => lab[t * 5 + f] === 1); }

// --- editing -------------------------------------------------------------------------------------

function pushUndo() { S.undo.push(S.labels.slice()); if (S.undo.length > 100) S.undo.shift(); }

function setRange(f, a, b, value) {
  const lo = Math.max(0, Math.min(a, b)), hi = Math.min(S.T - 1, Math.max(a, b));
  for (let t = lo; t <= hi; t++) S.labels[t * 5 + f] = value;
}

// The grasp under frame t: the run of frames where any finger is marked that holds t (else the nearest
// such run); [start, stop) or null. Which fingers take part is what a proposal gets wrong most (every
// finger is proposed in every grasp), so a whole finger is dropped from or added to a grasp with one key.
function graspAt(lab, t) {
  const runs = runsWhere((u) => lab[u * 5] || lab[u * 5 + 1] || lab[u * 5 + 2] || lab[u * 5 + 3] || lab[u * 5 + 4]);
  let best = null, bestD = Infinity;
  for (const [a, b] of runs) {
    const d = t < a ? a - t : t >= b ? t - b + 1 : 0;
    if (d < bestD) { best = [a, b]; bestD = d; }
  }
  return best;
}

function setFingerInGrasp(f, value) {
  const g = graspAt(S.labels, S.frame);
  if (!g) { status("no grasp marked to " + (value ? "add the finger to" : "drop the finger from")); return; }
  pushUndo(); setRange(f, g[0], g[1] - 1, value); draw();
}

function seek(t) {
  S.frame = Math.max(0, Math.min(S.T - 1, t));
  draw();
}

function hit(ev) {
  const r = tl.getBoundingClientRect(), g = geometry();
  const x = (ev.clientX - r.left) * (tl.width / r.width), y = (ev.clientY - r.top) * (tl.height / r.height);
  const t = Math.floor((x - g.labelW) / g.colW);
  const f = Math.floor((y - g.axisH) / g.rowH);
  return { t: Math.max(0, Math.min(S.T - 1, t)), f: f >= 0 && f < 5 ? f : -1, inLabels: x < g.labelW };
}

tl.addEventListener("mousedown", (ev) => {
  if (!S.labels || S.T === 0) return;
  const h = hit(ev);
  if (h.f >= 0 && !h.inLabels) {
    pushUndo();
    S.finger = h.f;
    const value = S.labels[h.t * 5 + h.f] ? 0 : 1;  // start on a mark: erase; elsewhere: paint
    S.drag = { f: h.f, start: h.t, value, before: S.labels.slice() };
    setRange(h.f, h.t, h.t, value);
    renderFingers();
  } else if (h.f >= 0) {
    S.finger = h.f; renderFingers();
  }
  seek(h.t);
  ev.preventDefault();
});

window.addEventListener("mousemove", (ev) => {
  if (!S.drag) return;
  const h = hit(ev);
  S.labels.set(S.drag.before);
  setRange(S.drag.f, S.drag.start, h.t, S.drag.value);
  seek(h.t);
});

window.addEventListener("mouseup", () => { S.drag = null; });

// --- saving --------------------------------------------------------------------------------------

// the server's per-session token, in the page it served: every write sends it back (no cross-site writes)
function pageToken() {
  const m = document.querySelector('meta[name="dppipe-token"]');
  return m ? m.content : "";
}

async function save() {
  if (!S.ep) return null;
  const ep = S.ep;
  status("saving…");
  const r = await fetch("/api/episodes/" + encodeURIComponent(ep) + "/labels", {
    method: "POST",
    headers: { "Content-Type": "application/json", "X-Dppipe-Token": pageToken() },
    body: JSON.stringify({ intervals: toIntervals(S.labels, S.T) }),
  });
  const out = await r.json();
  if (!r.ok) { status("save failed: " + out.error, true); return null; }
  if (S.ep === ep) { S.saved = S.labels.slice(); setState(out.state); }
  status("saved " + out.key.slice(0, 12));
  document.body.dataset.savedKey = out.key;
  const e = S.episodes.find((x) => x.episode === ep);
  if (e) { e.state = out.state; e.labels = out.key; }
  renderList();
  return out;
}

async function acceptAndNext() {
  const out = await save();
  if (out && out.next && out.next !== S.ep) openEpisode(out.next);
}

$("save").addEventListener("click", save);
$("accept").addEventListener("click", acceptAndNext);
$("first").addEventListener("click", () => seek(0));
$("prev").addEventListener("click", () => seek(S.frame - 1));
$("next").addEventListener("click", () => seek(S.frame + 1));
$("play").addEventListener("click", togglePlay);

// --- playback ------------------------------------------------------------------------------------

function togglePlay() {
  if (!S.T) return;
  S.playing = !S.playing;
  $("play").innerHTML = S.playing ? "&#x23F8;" : "&#x25B6;";
  if (S.playing) { if (S.frame >= S.T - 1) S.frame = 0; S.lastTick = performance.now(); requestAnimationFrame(tick); }
}

function tick(now) {
  if (!S.playing) return;
  const dt = 1000 / ((S.desc && S.desc.fps) || 30);
  if (now - S.lastTick >= dt) {
    const n = Math.floor((now - S.lastTick) / dt);
    S.lastTick += n * dt;
    if (S.frame + n >= S.T - 1) { seek(S.T - 1); togglePlay(); return; }
    seek(S.frame + n);
  }
  requestAnimationFrame(tick);
}

// --- keyboard ------------------------------------------------------------------------------------

window.addEventListener("keydown", (ev) => {
  if (!S.labels) return;
  const k = ev.key;
  if ((ev.ctrlKey || ev.metaKey) && k.toLowerCase() === "s") { ev.preventDefault(); save(); return; }
  if ((ev.ctrlKey || ev.metaKey) && k.toLowerCase() === "z") {
    ev.preventDefault();
    const prev = S.undo.pop();
    if (prev) { S.labels = prev; draw(); }
    return;
  }
  if (ev.ctrlKey || ev.metaKey || ev.altKey) return;
  const stepN = ev.shiftKey ? 10 : 1;
  if (k === "ArrowRight") seek(S.frame + stepN);
  else if (k === "ArrowLeft") seek(S.frame - stepN);
  else if (k === "Home") seek(0);
  else if (k === "End") seek(S.T - 1);
  else if (k === " ") togglePlay();
  else if (k >= "1" && k <= "5") { S.finger = Number(k) - 1; renderFingers(); drawTimeline(); }
  else if (k === "c" || k === "C") { pushUndo(); const i = S.frame * 5 + S.finger; S.labels[i] = S.labels[i] ? 0 : 1; draw(); }
  else if (k === "[") { S.mark = S.frame; drawTimeline(); }
  else if ((k === "]" || k === "x" || k === "X") && S.mark !== null) {
    pushUndo(); setRange(S.finger, S.mark, S.frame, k === "]" ? 1 : 0); S.mark = null; draw();
  }
  else if (k === "d" || k === "D") setFingerInGrasp(S.finger, 0);
  else if (k === "g" || k === "G") setFingerInGrasp(S.finger, 1);
  else if (k === "Enter") acceptAndNext();
  else return;
  ev.preventDefault();
});

window.addEventListener("resize", resizeTimeline);

// for tests and scripts: the state and the timeline's geometry
window.dppAnnot = { S, geometry, openEpisode, save, toIntervals, graspAt };

(async () => {
  await loadEpisodes();
  const wanted = decodeURIComponent(location.hash.slice(1));
  const first = S.episodes.find((e) => e.episode === wanted) || S.episodes.find((e) => e.state === "proposed") || S.episodes[0];
  if (first) openEpisode(first.episode);
  else status("no episodes with a contact proposal in this store");
})();
