// BVH text -> skeleton and per-frame world positions, for drawing only (the service does the
// real parsing). Same conventions as motion/bvh.py: rotation channels read left to right are
// an intrinsic Euler rotation (Zrotation Xrotation Yrotation -> Rz * Rx * Ry), and position
// channels replace the joint's OFFSET. End Sites become extra points so the head, hands and
// toes have tips.

export class BVHError extends Error {}

export function parseBVH(text) {
  const tokens = text.split(/\s+/).filter((t) => t.length > 0);
  let i = 0;
  const next = () => {
    if (i >= tokens.length) throw new BVHError("unexpected end of file");
    return tokens[i++];
  };
  const expect = (word) => {
    const t = next();
    if (t !== word) throw new BVHError(`expected ${word}, found ${t}`);
  };
  const num = () => {
    const v = Number(next());
    if (!Number.isFinite(v)) throw new BVHError(`expected a number, found ${tokens[i - 1]}`);
    return v;
  };

  const names = [];
  const parents = [];
  const offsets = [];
  const channels = [];
  const isEnd = [];

  expect("HIERARCHY");
  const stack = [];
  let kw = next();
  if (kw !== "ROOT") throw new BVHError("expected ROOT");
  for (;;) {
    if (kw === "ROOT" || kw === "JOINT" || kw === "End") {
      const name = kw === "End" ? (next(), `${names[stack[stack.length - 1]]}_end`) : next();
      expect("{");
      const j = names.length;
      names.push(name);
      parents.push(stack.length ? stack[stack.length - 1] : -1);
      isEnd.push(kw === "End");
      expect("OFFSET");
      offsets.push([num(), num(), num()]);
      const chans = [];
      if (kw !== "End") {
        expect("CHANNELS");
        const n = num();
        for (let c = 0; c < n; c++) chans.push(next());
      }
      channels.push(chans);
      stack.push(j);
    } else if (kw === "}") {
      stack.pop();
      if (!stack.length) break;
    } else {
      throw new BVHError(`unexpected ${kw} in the hierarchy`);
    }
    kw = next();
  }
  expect("MOTION");
  expect("Frames:");
  const numFrames = num();
  expect("Frame");
  expect("Time:");
  const frameTime = num();
  const width = channels.reduce((a, c) => a + c.length, 0);
  if (tokens.length - i < numFrames * width) throw new BVHError(`expected ${numFrames} frames of ${width} values`);
  const values = new Float64Array(numFrames * width);
  for (let k = 0; k < values.length; k++) values[k] = Number(tokens[i + k]);
  return { names, parents, offsets, channels, isEnd, numFrames, frameTime, width, values };
}

// 3x3 row-major rotation about one axis (angle in degrees).
function axisMatrix(axis, deg) {
  const a = (deg * Math.PI) / 180;
  const c = Math.cos(a);
  const s = Math.sin(a);
  if (axis === "X") return [1, 0, 0, 0, c, -s, 0, s, c];
  if (axis === "Y") return [c, 0, s, 0, 1, 0, -s, 0, c];
  return [c, -s, 0, s, c, 0, 0, 0, 1];
}

function mul(a, b) {
  const o = new Array(9);
  for (let r = 0; r < 3; r++) {
    for (let c = 0; c < 3; c++) {
      o[3 * r + c] = a[3 * r] * b[c] + a[3 * r + 1] * b[3 + c] + a[3 * r + 2] * b[6 + c];
    }
  }
  return o;
}

const IDENTITY = [1, 0, 0, 0, 1, 0, 0, 0, 1];

// World positions of every joint (End Sites included): Float32Array(numFrames * J * 3).
export function worldPositions(bvh) {
  const J = bvh.names.length;
  const out = new Float32Array(bvh.numFrames * J * 3);
  const rot = new Array(J);
  const pos = new Array(J);
  for (let f = 0; f < bvh.numFrames; f++) {
    let col = f * bvh.width;
    for (let j = 0; j < J; j++) {
      const local = bvh.offsets[j].slice();
      let r = IDENTITY;
      for (const ch of bvh.channels[j]) {
        const v = bvh.values[col++];
        const axis = ch[0].toUpperCase();
        if (ch.endsWith("position")) local["XYZ".indexOf(axis)] = v;
        else r = mul(r, axisMatrix(axis, v));
      }
      const p = bvh.parents[j];
      if (p < 0) {
        rot[j] = r;
        pos[j] = local;
      } else {
        const pr = rot[p];
        const pp = pos[p];
        pos[j] = [
          pp[0] + pr[0] * local[0] + pr[1] * local[1] + pr[2] * local[2],
          pp[1] + pr[3] * local[0] + pr[4] * local[1] + pr[5] * local[2],
          pp[2] + pr[6] * local[0] + pr[7] * local[1] + pr[8] * local[2],
        ];
        rot[j] = mul(pr, r);
      }
      out.set(pos[j], (f * J + j) * 3);
    }
  }
  return out;
}

// The joint whose position channels move: the trajectory (Bandai: Hips), else the root.
export function trajectoryJoint(bvh, positions) {
  const J = bvh.names.length;
  for (let j = 0; j < J; j++) {
    if (!bvh.channels[j].some((c) => c.endsWith("position"))) continue;
    const lo = [Infinity, Infinity, Infinity];
    const hi = [-Infinity, -Infinity, -Infinity];
    for (let f = 0; f < bvh.numFrames; f++) {
      for (let a = 0; a < 3; a++) {
        const x = positions[(f * J + j) * 3 + a];
        lo[a] = Math.min(lo[a], x);
        hi[a] = Math.max(hi[a], x);
      }
    }
    const spread = Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]);
    if (spread > 1e-6) return j;
  }
  return 0;
}

export function countFrames(text) {
  const m = /Frames:\s*(\d+)/.exec(text);
  return m ? Number(m[1]) : 0;
}
