// Keys inside the gap: "frame N of the before / after clip is the pose at transition frame K".
// A key goes to POST /interpolate as {frame: K, bvh: "<that frame's line>"}: the service reads
// the line in the before clip's channel layout, so a key from the after clip needs the same
// layout (a Bandai pair has it). Pure functions: tests/test_web.py runs them under node too.

import { parseBVH } from "./bvh.js";

// The numbers of frame `frame` (0-based) of a BVH text, as the file writes them.
export function frameLine(text, frame) {
  const motion = text.split(/^\s*MOTION\s*$/m)[1];
  const head = motion && /Frame\s+Time\s*:\s*\S+/.exec(motion);
  if (!head) throw new Error("the clip has no MOTION block");
  const bvh = parseBVH(text);
  if (!(frame >= 0 && frame < bvh.numFrames)) {
    throw new Error(`the clip has frames 1\u2013${bvh.numFrames}, not ${frame + 1}`);
  }
  const tokens = motion.slice(head.index + head[0].length).split(/\s+/).filter((t) => t.length > 0);
  return tokens.slice(frame * bvh.width, (frame + 1) * bvh.width).join(" ");
}

// Whether two BVH texts share joints and channels (a frame line of one is a pose of the other).
export function sameLayout(a, b) {
  const x = parseBVH(a);
  const y = parseBVH(b);
  return x.names.length === y.names.length &&
    x.names.every((n, j) => n === y.names[j] && x.channels[j].join(" ") === y.channels[j].join(" "));
}

// A key to add: {source: "before" | "after", clipFrame (1-based), at (transition frame)},
// checked against the clips and the gap (null: the AIN chooses it). Throws what is wrong.
export function checkKey(key, clips, gap) {
  const src = clips[key.source];
  if (!src) throw new Error(`load the ${key.source} clip first`);
  if (!Number.isInteger(key.at) || key.at < 1) throw new Error("the transition frame must be 1 or more");
  if (gap !== null && key.at > gap) throw new Error(`the transition has frames 1\u2013${gap}, not ${key.at}`);
  if (key.source === "after" && clips.before && !sameLayout(clips.before.text, src.text)) {
    throw new Error("the after clip's joints or channels differ from the before clip's: take the key from the before clip");
  }
  frameLine(src.text, key.clipFrame - 1); // throws for a frame the clip does not have
}

// The request's keys, in the list's order (a 422 names a key by this index).
export function requestKeys(keys, clips) {
  return keys.map((k) => ({ frame: k.at, bvh: frameLine(clips[k.source].text, k.clipFrame - 1) }));
}

// A key list sorted by transition frame; a key at a frame that has one replaces it.
export function addKey(keys, key) {
  return [...keys.filter((k) => k.at !== key.at), key].sort((a, b) => a.at - b.at);
}

export function keyLabel(k) {
  return `frame ${k.at} \u2190 ${k.source} frame ${k.clipFrame}`;
}

// What to do about a refused request, by its error code (the service's message says what).
const HINTS = {
  frames_required: "keys need a set gap: turn auto off",
  keys_unsupported: "this model was trained without keys: clear them, or use Interp",
  invalid_key: "change or remove that key",
};

export function errorHint(code) {
  return HINTS[code] || "";
}

// Where the keys sit on the scrubber (0..1), for a stitched clip of `total` frames whose
// transition starts after `nBefore` frames.
export function markPositions(ats, nBefore, total) {
  return ats.map((at) => (total > 1 ? (nBefore + at - 1) / (total - 1) : 0));
}
