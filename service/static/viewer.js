// The 3D view: skeletons as joints (spheres) and bones (cylinders), coloured by segment
// (before / transition / after), the trajectory drawn on the ground, orbit camera.

import * as THREE from "three";
import { OrbitControls } from "./OrbitControls.js";

export const COLORS = {
  context: 0x9aa7bd, // before and after
  transition: 0xff7a1a, // DMIN's frames
  interp: 0x2fbf71, // the Interp baseline's frames
};

const UP = new THREE.Vector3(0, 1, 0);

class SkeletonMesh {
  // positions: Float32Array(F * J * 3); parents: J; segments: [nBefore, nTransition, nAfter].
  constructor(scene, clip, transitionColor, radius, shift, label) {
    this.clip = clip;
    this.label = label;
    this.shift = shift;
    this.transitionColor = new THREE.Color(transitionColor);
    this.contextColor = new THREE.Color(COLORS.context);
    const J = clip.parents.length;
    // Joints above the trajectory joint (Bandai's joint_Root, parked at the origin) are not
    // part of the body: neither they nor the link down to the trajectory joint are drawn.
    this.hidden = new Set();
    for (let j = clip.parents[clip.trajectory]; j >= 0; j = clip.parents[j]) this.hidden.add(j);
    this.bones = [];
    for (let j = 0; j < J; j++) {
      if (clip.parents[j] >= 0 && !this.hidden.has(j) && !this.hidden.has(clip.parents[j])) this.bones.push([clip.parents[j], j]);
    }
    this.material = new THREE.MeshStandardMaterial({ color: this.contextColor, roughness: 0.55, metalness: 0.05 });
    const sphere = new THREE.SphereGeometry(radius * 1.5, 14, 10);
    const cyl = new THREE.CylinderGeometry(radius, radius, 1, 10, 1);
    cyl.translate(0, 0.5, 0); // from the parent joint (y = 0) to the child (y = 1)
    this.joints = new THREE.InstancedMesh(sphere, this.material, J);
    this.links = new THREE.InstancedMesh(cyl, this.material, this.bones.length);
    for (const m of [this.joints, this.links]) {
      m.instanceMatrix.setUsage(THREE.DynamicDrawUsage);
      m.frustumCulled = false;
      scene.add(m);
    }
    this.trail = this.#trail(scene, transitionColor);
    this.m = new THREE.Matrix4();
    this.q = new THREE.Quaternion();
    this.a = new THREE.Vector3();
    this.b = new THREE.Vector3();
    this.s = new THREE.Vector3();
  }

  // The trajectory on the ground, coloured by segment.
  #trail(scene, transitionColor) {
    const { positions, trajectory, numFrames, segments, groundY } = this.clip;
    const J = this.clip.parents.length;
    const pts = new Float32Array(numFrames * 3);
    const cols = new Float32Array(numFrames * 3);
    const ctx = new THREE.Color(COLORS.context);
    const tr = new THREE.Color(transitionColor);
    for (let f = 0; f < numFrames; f++) {
      const o = (f * J + trajectory) * 3;
      pts.set([positions[o] + this.shift.x, groundY + 0.2, positions[o + 2] + this.shift.z], f * 3);
      const c = f >= segments[0] && f < segments[0] + segments[1] ? tr : ctx;
      cols.set([c.r, c.g, c.b], f * 3);
    }
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(pts, 3));
    g.setAttribute("color", new THREE.BufferAttribute(cols, 3));
    const line = new THREE.Line(g, new THREE.LineBasicMaterial({ vertexColors: true }));
    scene.add(line);
    return line;
  }

  segmentOf(f) {
    const [nb, nt] = this.clip.segments;
    return f < nb ? "before" : f < nb + nt ? "transition" : "after";
  }

  show(f) {
    const { positions, numFrames } = this.clip;
    const J = this.clip.parents.length;
    f = Math.min(Math.max(f, 0), numFrames - 1);
    this.material.color.copy(this.segmentOf(f) === "transition" ? this.transitionColor : this.contextColor);
    const base = f * J * 3;
    const at = (j, v) => v.set(positions[base + 3 * j], positions[base + 3 * j + 1], positions[base + 3 * j + 2]).add(this.shift);
    for (let j = 0; j < J; j++) {
      if (this.hidden.has(j)) this.m.makeScale(0, 0, 0);
      else this.m.makeTranslation(at(j, this.a));
      this.joints.setMatrixAt(j, this.m);
    }
    this.bones.forEach(([p, c], k) => {
      at(p, this.a);
      at(c, this.b).sub(this.a);
      const len = this.b.length();
      this.q.setFromUnitVectors(UP, len > 1e-9 ? this.b.normalize() : UP);
      this.m.compose(this.a, this.q, this.s.set(1, Math.max(len, 1e-6), 1));
      this.links.setMatrixAt(k, this.m);
    });
    this.joints.instanceMatrix.needsUpdate = true;
    this.links.instanceMatrix.needsUpdate = true;
  }

  // The highest joint of frame f (for the name tag above the figure).
  top(f) {
    const { positions, numFrames } = this.clip;
    const J = this.clip.parents.length;
    const base = Math.min(Math.max(f, 0), numFrames - 1) * J * 3;
    let best = -1;
    for (let j = 0; j < J; j++) {
      if (!this.hidden.has(j) && (best < 0 || positions[base + 3 * j + 1] > positions[base + 3 * best + 1])) best = j;
    }
    return new THREE.Vector3(positions[base + 3 * best], positions[base + 3 * best + 1], positions[base + 3 * best + 2]).add(this.shift);
  }

  dispose(scene) {
    this.label?.remove();
    for (const o of [this.joints, this.links, this.trail]) {
      scene.remove(o);
      o.geometry.dispose();
    }
    this.material.dispose();
    this.trail.material.dispose();
  }
}

export class Viewer {
  constructor(canvas) {
    this.canvas = canvas;
    // preserveDrawingBuffer: the canvas can be read back (screenshots, the browser test).
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x171a21);
    this.camera = new THREE.PerspectiveCamera(40, 1, 1, 1e5);
    this.camera.position.set(300, 250, 500);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.enableDamping = false;
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x30343c, 1.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(1, 2, 1.5);
    this.scene.add(sun);
    this.grid = null;
    this.skeletons = [];
    this.follow = null;
    this.tracked = null;
    new ResizeObserver(() => this.resize()).observe(canvas.parentElement);
    this.resize();
    this.frame = 0;
    this.controls.addEventListener("change", () => {
      this.render();
      this.#tags(this.frame);
    });
  }

  resize() {
    const el = this.canvas.parentElement;
    const w = Math.max(el.clientWidth, 1);
    const h = Math.max(el.clientHeight, 1);
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.render();
    this.#tags(this.frame);
  }

  // clips: [{clip, color, shift: THREE.Vector3, name}]; the first sets the camera and the ground.
  setClips(clips) {
    for (const s of this.skeletons) s.dispose(this.scene);
    const box = new THREE.Box3();
    const v = new THREE.Vector3();
    for (const { clip, shift } of clips) {
      const p = clip.positions;
      for (let k = 0; k < p.length; k += 3) box.expandByPoint(v.set(p[k], p[k + 1], p[k + 2]).add(shift));
    }
    const size = box.getSize(new THREE.Vector3());
    const height = clips[0].clip.height;
    this.skeletons = clips.map(({ clip, color, shift, name }) => {
      const tag = document.createElement("div");
      tag.className = "tag";
      tag.textContent = name || "";
      tag.style.color = `#${new THREE.Color(color).getHexString()}`;
      this.canvas.parentElement.appendChild(tag);
      return new SkeletonMesh(this.scene, clip, color, height * 0.016, shift, tag);
    });
    if (this.grid) {
      this.scene.remove(this.grid);
      this.grid.geometry.dispose();
    }
    const extent = Math.max(size.x, size.z, height * 4) * 1.3;
    const step = Math.pow(10, Math.round(Math.log10(height / 4)));
    this.grid = new THREE.GridHelper(Math.ceil(extent / step) * step, Math.ceil(extent / step), 0x3b4150, 0x262a33);
    const c = box.getCenter(new THREE.Vector3());
    this.grid.position.set(c.x, clips[0].clip.groundY, c.z);
    this.scene.add(this.grid);
    // The camera follows the first clip's trajectory joint; orbiting and zooming move it
    // relative to the body, so the figure stays in view over a long walk.
    if (this.follow !== clips[0].clip) this.tracked = null; // a new result: a fresh view
    this.follow = clips[0].clip;
    this.height = height;
    this.camera.near = height / 50;
    this.camera.far = extent * 20;
    this.camera.updateProjectionMatrix();
  }

  #track(frame) {
    const clip = this.follow;
    if (!clip) return;
    const J = clip.parents.length;
    const f = Math.min(Math.max(frame, 0), clip.numFrames - 1);
    const o = (f * J + clip.trajectory) * 3;
    const p = new THREE.Vector3(clip.positions[o], clip.groundY + this.height * 0.5, clip.positions[o + 2]);
    if (this.skeletons.length > 1) p.x += this.skeletons[1].shift.x / 2; // both figures in view
    if (this.tracked === null) {
      // First view: from the front-right, a little above, three body heights away.
      const h = this.height;
      this.camera.position.set(p.x + 2.2 * h, p.y + 0.9 * h, p.z + 2.6 * h);
    } else {
      this.camera.position.add(p.clone().sub(this.tracked));
    }
    this.controls.target.copy(p);
    this.tracked = p;
    this.controls.update();
  }

  show(frame) {
    this.frame = frame;
    for (const s of this.skeletons) s.show(frame);
    this.#track(frame);
    this.render();
    this.#tags(frame);
  }

  // Name tags above the figures, in page pixels.
  #tags(frame) {
    const rect = this.canvas.getBoundingClientRect();
    for (const s of this.skeletons) {
      const p = s.top(frame);
      p.y += this.height * 0.12;
      p.project(this.camera);
      const visible = p.z > -1 && p.z < 1;
      s.label.style.display = visible ? "block" : "none";
      s.label.style.left = `${((p.x + 1) / 2) * rect.width}px`;
      s.label.style.top = `${((1 - p.y) / 2) * rect.height}px`;
    }
  }

  render() {
    this.renderer.render(this.scene, this.camera);
  }
}
