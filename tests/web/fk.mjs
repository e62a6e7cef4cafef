// World positions from the page's own BVH code (service/static/bvh.js), for tests/test_web.py
// to compare with motion.kinematics.fk:  node tests/web/fk.mjs clip.bvh  ->  JSON on stdout.
import { readFileSync } from "node:fs";
import { parseBVH, trajectoryJoint, worldPositions } from "../../service/static/bvh.js";

const bvh = parseBVH(readFileSync(process.argv[2], "utf8"));
const positions = worldPositions(bvh);
process.stdout.write(JSON.stringify({
  names: bvh.names,
  isEnd: bvh.isEnd,
  numFrames: bvh.numFrames,
  frameTime: bvh.frameTime,
  trajectory: trajectoryJoint(bvh, positions),
  positions: Array.from(positions),
}));
