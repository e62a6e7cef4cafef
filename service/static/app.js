// The preview page: pick two clips, ask POST /interpolate for before + transition + after as
// one BVH (and the Interp baseline for the same gap when asked), play it as a 3D skeleton. A
// chosen clip also goes to POST /rig: the Rig panel shows how the service maps its joints. Keys
// (a frame of either clip as the pose at a transition frame) go with the request and are marked
// on the timeline.

import * as THREE from "three";
import { countFrames, parseBVH, trajectoryJoint, worldPositions } from "./bvh.js";
import { addKey, checkKey, errorHint, keyLabel, markPositions, requestKeys } from "./keys.js";
import { rigFailure, rigSummary } from "./rig.js";
import { COLORS, Viewer } from "./viewer.js";

const $ = (id) => document.getElementById(id);
const state = {
  before: null, // {name, text}
  after: null,
  dmin: null, // {resp, clip, keys: transition frames of the keys it went through}
  keys: [], // [{source, clipFrame, at}], sorted by at
  interp: null,
  rig: null, // {name, info} or {name, error}: the last POST /rig answer shown
  frame: 0,
  playing: false,
  last: 0,
};
let viewer = null;

function status(text, kind = "") {
  const el = $("status");
  el.textContent = text;
  el.className = kind;
}

function headers(json = false) {
  const h = {};
  if (json) h["Content-Type"] = "application/json";
  const token = $("token").value.trim();
  if (token) h.Authorization = `Bearer ${token}`;
  return h;
}

async function call(path, options = {}) {
  // Relative URLs: the page also works behind a reverse proxy that mounts it under a prefix.
  const r = await fetch(path, { ...options, headers: { ...headers(!!options.body), ...(options.headers || {}) } });
  const isJSON = (r.headers.get("Content-Type") || "").includes("json");
  const body = isJSON ? await r.json() : await r.text();
  if (!r.ok) {
    const e = isJSON && body.error ? body.error : { code: `http_${r.status}`, message: String(body).slice(0, 200) };
    const what = r.status === 401 ? "enter the service token under Service" : errorHint(e.code);
    if (r.status === 401) $("service").open = true;
    const err = new Error(what ? `${e.message} (${what})` : e.message);
    err.code = e.code;
    err.details = e.details;
    throw err;
  }
  return body;
}

function refreshButtons() {
  $("interpolate").disabled = !(state.before && state.after);
  $("clip-names").textContent = state.before && state.after
    ? `${state.before.name} (${countFrames(state.before.text)} frames) \u2192 ${state.after.name} (${countFrames(state.after.text)} frames)`
    : state.before || state.after ? "Choose the other clip too." : "No clips yet.";
}

async function readFile(input, slot) {
  const file = input.files[0];
  if (!file) return;
  state[slot] = { name: file.name, text: await file.text() };
  refreshButtons();
  // The before clip's skeleton is the answer's; the after clip's is shown until there is one.
  if (slot === "before" || !state.before) inspectRig(state[slot]);
}

let rigSeq = 0;

async function inspectRig(clip) {
  const seq = ++rigSeq;
  let view;
  let got;
  try {
    const info = await call("rig", { method: "POST", body: JSON.stringify({ clip: { bvh: clip.text } }) });
    view = rigSummary(info, clip.name);
    got = { name: clip.name, info };
  } catch (e) {
    view = rigFailure(e.message, clip.name);
    got = { name: clip.name, error: e.message };
  }
  if (seq !== rigSeq) return; // a clip chosen since then has its own answer coming
  state.rig = got;
  showRig(view);
}

function cell(tag, text) {
  const el = document.createElement(tag);
  el.textContent = text;
  return el;
}

function showRig(view) {
  const panel = $("rig");
  panel.hidden = false;
  $("rig-title").textContent = view.title;
  const w = $("rig-warning");
  w.textContent = view.warning;
  w.hidden = !view.warning;
  // Open by itself only when something is wrong: a good mapping stays one line.
  if (view.warning) panel.open = true;
  $("rig-facts").replaceChildren(...view.facts.flatMap(([k, v]) => [cell("dt", k), cell("dd", v)]));
  $("rig-joints").hidden = view.rows.length === 0;
  $("rig-joints").tBodies[0].replaceChildren(...view.rows.map(([c, m]) => {
    const tr = document.createElement("tr");
    tr.append(cell("td", c), cell("td", m));
    return tr;
  }));
  $("rig-carried").textContent = view.carried;
  $("rig-missing").textContent = view.missing;
  panel.dataset.state = view.ok ? "ok" : "error";
}

async function useExamples() {
  try {
    status("Loading the bundled clips\u2026");
    const [walk, wave] = await Promise.all([call("examples/walk.bvh"), call("examples/wave.bvh")]);
    state.before = { name: "walk.bvh", text: walk };
    state.after = { name: "wave.bvh", text: wave };
    refreshButtons();
    inspectRig(state.before);
    status("Bundled clips loaded (Bandai-Namco-Research-Motiondataset-2, CC BY-NC 4.0).");
  } catch (e) {
    status(e.message, "error");
  }
}

// A stitched BVH (before + transition + after) -> what the viewer draws.
function clipFromBVH(text, nBefore, nTransition) {
  const bvh = parseBVH(text);
  const positions = worldPositions(bvh);
  const J = bvh.names.length;
  let minY = Infinity;
  let maxY = -Infinity;
  for (let k = 1; k < positions.length; k += 3) {
    minY = Math.min(minY, positions[k]);
    maxY = Math.max(maxY, positions[k]);
  }
  // Height from the first frame only: a jump must not shrink the figure.
  let h0 = -Infinity;
  let l0 = Infinity;
  for (let j = 0; j < J; j++) {
    h0 = Math.max(h0, positions[3 * j + 1]);
    l0 = Math.min(l0, positions[3 * j + 1]);
  }
  return {
    bvh,
    positions,
    parents: bvh.parents,
    numFrames: bvh.numFrames,
    frameTime: bvh.frameTime,
    segments: [nBefore, nTransition, bvh.numFrames - nBefore - nTransition],
    trajectory: trajectoryJoint(bvh, positions),
    groundY: Math.min(minY, 0),
    height: Math.max(h0 - l0, 1e-3),
  };
}

function request(method, frames) {
  const body = {
    before: { bvh: state.before.text },
    after: { bvh: state.after.text },
    frames,
    method,
    ik: $("ik").checked,
    output: "bvh",
    include_context: true,
  };
  if (state.keys.length) body.keys = requestKeys(state.keys, state);
  return body;
}

function gap() {
  return $("auto").checked ? null : Number($("frames").value);
}

function showKeys(bad = -1) {
  $("key-list").replaceChildren(...state.keys.map((k, i) => {
    const li = document.createElement("li");
    if (i === bad) li.className = "error";
    const remove = cell("button", "\u00d7");
    remove.type = "button";
    remove.title = "remove this key";
    remove.addEventListener("click", () => {
      state.keys.splice(i, 1);
      showKeys();
    });
    li.append(cell("span", keyLabel(k)), remove);
    return li;
  }));
  $("key-clear").disabled = state.keys.length === 0;
}

function addKeyFromForm() {
  const key = { source: $("key-source").value, clipFrame: Number($("key-clip-frame").value), at: Number($("key-at").value) };
  try {
    checkKey(key, state, gap());
  } catch (e) {
    status(`Key not added: ${e.message}.`, "error");
    return;
  }
  state.keys = addKey(state.keys, key);
  showKeys();
  status(`Key at transition frame ${key.at}: ${key.source} frame ${key.clipFrame}.`);
}

function showMarks() {
  const clip = state.dmin?.clip;
  const at = clip ? markPositions(state.dmin.keys, clip.segments[0], clip.numFrames) : [];
  $("key-marks").replaceChildren(...at.map((x, i) => {
    const mark = document.createElement("i");
    mark.style.left = `${(100 * x).toFixed(3)}%`;
    mark.title = `key at transition frame ${state.dmin.keys[i]}`;
    return mark;
  }));
}

async function fetchInterp() {
  if (!state.dmin) return;
  const n = state.dmin.resp.frames;
  const resp = await call("interpolate", { method: "POST", body: JSON.stringify(request("slerp", n)) });
  state.interp = { resp, clip: clipFromBVH(resp.bvh, countFrames(state.before.text), resp.frames) };
}

async function interpolate() {
  const button = $("interpolate");
  button.disabled = true;
  try {
    status("Interpolating\u2026");
    const body = request("dmin", gap());
    const resp = await call("interpolate", { method: "POST", body: JSON.stringify(body) });
    const nBefore = countFrames(state.before.text);
    state.dmin = { resp, clip: clipFromBVH(resp.bvh, nBefore, resp.frames), keys: (body.keys || []).map((k) => k.frame) };
    showKeys();
    state.interp = null;
    if ($("show-interp").checked) await fetchInterp();
    const dl = $("download");
    if (dl.dataset.url) URL.revokeObjectURL(dl.dataset.url);
    dl.dataset.url = URL.createObjectURL(new Blob([resp.bvh], { type: "text/plain" }));
    dl.href = dl.dataset.url;
    dl.download = `${state.before.name.replace(/\.bvh$/i, "")}-to-${state.after.name.replace(/\.bvh$/i, "")}.bvh`;
    dl.classList.remove("disabled");
    dl.removeAttribute("aria-disabled");
    const how = resp.frames_source === "ain" ? "chosen by the AIN" : "requested";
    const nk = state.dmin.keys.length;
    const through = nk ? `, through ${nk} key${nk > 1 ? "s" : ""}` : "";
    const chose = resp.self_check ? resp.self_check.method : "dmin";
    const check = chose === "slerp" ? " (the self-check found it better than dmin in these clips)"
      : chose === "base" ? " (its base curve: the self-check found it better in these clips)" : "";
    status(`${resp.frames} transition frames (${how}), ${resp.method}${check}${resp.ik_applied ? " + IK" : ""}${through}, ` +
      `${resp.timing_ms.total.toFixed(0)} ms on the server.`, "ok");
    setupView(nBefore + Math.floor(resp.frames / 2));
    play(true);
  } catch (e) {
    status(e.message, "error");
    // A refused key is marked in the list (the service names it by its index in the request).
    showKeys(e.code === "invalid_key" && Number.isInteger(e.details?.key) ? e.details.key : -1);
  } finally {
    button.disabled = !(state.before && state.after);
  }
}

function setupView(frame) {
  const clips = [{ clip: state.dmin.clip, color: COLORS.transition, shift: new THREE.Vector3(), name: "DMIN" }];
  if ($("show-interp").checked && state.interp) {
    // Beside: one body height to the side.
    clips.push({ clip: state.interp.clip, color: COLORS.interp, shift: new THREE.Vector3(state.dmin.clip.height, 0, 0),
      name: "Interp" });
  }
  viewer.setClips(clips);
  showMarks();
  const s = $("scrubber");
  s.max = String(state.dmin.clip.numFrames - 1);
  s.disabled = false;
  $("play").disabled = false;
  show(frame);
}

function show(frame) {
  const clip = state.dmin.clip;
  state.frame = ((frame % clip.numFrames) + clip.numFrames) % clip.numFrames;
  viewer.show(state.frame);
  $("scrubber").value = String(state.frame);
  const [nb, nt] = clip.segments;
  const seg = state.frame < nb ? "before" : state.frame < nb + nt ? "transition" : "after";
  const key = seg === "transition" && state.dmin.keys.includes(state.frame - nb + 1) ? " \u00b7 key" : "";
  $("frame-label").textContent = `${state.frame + 1} / ${clip.numFrames} \u00b7 ${seg}${key}`;
  $("frame-label").dataset.segment = seg;
}

function play(on) {
  state.playing = on;
  $("play").innerHTML = on ? "&#10074;&#10074;" : "&#9654;";
  $("play").setAttribute("aria-label", on ? "pause" : "play");
  state.last = performance.now();
}

function tick(now) {
  if (state.playing && state.dmin) {
    const dt = state.dmin.clip.frameTime * 1000;
    if (now - state.last >= dt) {
      const steps = Math.floor((now - state.last) / dt);
      state.last += steps * dt;
      show(state.frame + steps);
    }
  }
  requestAnimationFrame(tick);
}

async function loadModelInfo() {
  try {
    const m = await call("model");
    const max = m.limits && m.limits.max_gap;
    if (max) $("frames").max = String(max);
    const classes = (m.classes || []).join(", ");
    $("model-info").textContent = `Model ${m.generator?.metadata?.["dmin.model_version"] ?? ""}: ` +
      `${m.layout.names.length} joints at ${Math.round(m.fps)} fps; gaps 1\u2013${max}; AIN classes ${classes}.`;
  } catch (e) {
    $("model-info").textContent = `Model info unavailable: ${e.message}`;
  }
}

function main() {
  try {
    viewer = new Viewer($("canvas"));
  } catch (e) {
    status(`3D view unavailable (WebGL): ${e.message}`, "error");
    return;
  }
  $("token").value = sessionStorage.getItem("dmin-token") || "";
  $("token").addEventListener("change", () => {
    sessionStorage.setItem("dmin-token", $("token").value.trim());
    loadModelInfo();
    if (state.rig?.error && state.before) inspectRig(state.before); // refused for the token, maybe
  });
  $("before-file").addEventListener("change", (e) => readFile(e.target, "before"));
  $("after-file").addEventListener("change", (e) => readFile(e.target, "after"));
  $("use-examples").addEventListener("click", useExamples);
  $("interpolate").addEventListener("click", interpolate);
  $("auto").addEventListener("change", () => { $("frames").disabled = $("auto").checked; });
  $("key-add").addEventListener("click", addKeyFromForm);
  $("key-clear").addEventListener("click", () => {
    state.keys = [];
    showKeys();
  });
  $("play").addEventListener("click", () => play(!state.playing));
  $("scrubber").addEventListener("input", (e) => {
    play(false);
    show(Number(e.target.value));
  });
  $("show-interp").addEventListener("change", async () => {
    if (!state.dmin) return;
    try {
      if ($("show-interp").checked && !state.interp) {
        status("Asking for the Interp baseline\u2026");
        await fetchInterp();
        status("Interp (SLERP) beside DMIN, same gap.", "ok");
      }
      setupView(state.frame);
    } catch (e) {
      status(e.message, "error");
    }
  });
  $("download").addEventListener("click", (e) => {
    if ($("download").classList.contains("disabled")) e.preventDefault();
  });
  document.addEventListener("keydown", (e) => {
    if (e.target.tagName === "INPUT" || !state.dmin) return;
    if (e.code === "Space") { e.preventDefault(); play(!state.playing); }
    if (e.code === "ArrowRight") { play(false); show(state.frame + 1); }
    if (e.code === "ArrowLeft") { play(false); show(state.frame - 1); }
  });
  refreshButtons();
  loadModelInfo();
  requestAnimationFrame(tick);
  // For scripts and tests: what is on screen.
  window.dminPreview = { state, show, play, inspectRig };
}

main();
