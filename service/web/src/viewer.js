// The 3-D view of a job's mesh (three.js): the boundary surface document (the API's surface),
// colored by boundary tag or by quality, with its sharp edges; an optional clipping plane that
// cuts the surface away on one side and shows the whole tetrahedra (from /volume) it cuts.

import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

export const TAG_COLORS = [
  "#4e79a7", "#f28e2b", "#e15759", "#76b7b2", "#59a14f",
  "#edc948", "#b07aa1", "#ff9da7", "#9c755f", "#bab0ac",
];

// quality ramp: (value in [0, 1], color), used for angles over 0-50 degrees and shape over 0-1
const RAMP = [
  [0.0, "#a50026"],
  [0.2, "#f46d43"],
  [0.4, "#fee08b"],
  [0.7, "#a6d96a"],
  [1.0, "#1a9850"],
];
export const QUALITY_FULL_DEG = 50;
const SHARP_DEG = 30;
const AXES = { x: 0, y: 1, z: 2 };

const rampColors = RAMP.map(([t, hex]) => [t, new THREE.Color(hex)]);

export function rampCss() {
  return `linear-gradient(to right, ${RAMP.map(([t, c]) => `${c} ${t * 100}%`).join(", ")})`;
}

function rampColor(t, out) {
  const v = Math.min(1, Math.max(0, Number.isFinite(t) ? t : 0));
  for (let i = 1; i < rampColors.length; i++) {
    const [t1, c1] = rampColors[i];
    if (v <= t1) {
      const [t0, c0] = rampColors[i - 1];
      return out.copy(c0).lerp(c1, (v - t0) / (t1 - t0 || 1));
    }
  }
  return out.copy(rampColors[rampColors.length - 1][1]);
}

export function tagColor(tag) {
  return TAG_COLORS[(Math.max(1, tag) - 1) % TAG_COLORS.length];
}

export class Viewer {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    this.renderer.setClearColor(0xffffff, 1);
    this.renderer.localClippingEnabled = true;
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(35, 4 / 3, 0.01, 100);
    this.scene.add(new THREE.AmbientLight(0xffffff, 1.1));
    const key = new THREE.DirectionalLight(0xffffff, 2.2);
    key.position.set(0.5, 0.8, 1.0);
    this.camera.add(key);
    this.scene.add(this.camera);
    this.plane = new THREE.Plane(new THREE.Vector3(0, 0, -1), 0);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.addEventListener("change", () => this.render());
    this.group = new THREE.Group();
    this.scene.add(this.group);
    this.colorBy = "tag";
    this.clip = { on: false, axis: "z", t: 0.5 };
    this.showEdges = true;
    this.renders = 0;
    canvas.addEventListener("keydown", (ev) => this.onKey(ev));
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
  }

  resize() {
    const w = Math.max(1, this.canvas.clientWidth);
    const h = Math.max(1, this.canvas.clientHeight);
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  render() {
    this.renderer.render(this.scene, this.camera);
    this.renders += 1;
    this.canvas.dataset.renders = String(this.renders);
  }

  clear() {
    for (const obj of [...this.group.children]) {
      this.group.remove(obj);
      obj.geometry.dispose();
      obj.material.dispose();
    }
    this.surface = null;
    this.volume = null;
    this.canvas.dataset.triangles = "0";
    this.canvas.dataset.cutTets = "0";
    this.render();
  }

  /** Show a surface document; `volume` (or null) enables the clipping plane's tets. */
  setMesh(surface, volume) {
    this.clear();
    this.surface = surface;
    this.volume = volume;
    const P = surface.positions;
    const T = surface.triangles;
    const nTri = T.length / 3;
    const pos = new Float32Array(nTri * 9);
    for (let f = 0; f < nTri; f++) {
      for (let k = 0; k < 3; k++) {
        const v = T[3 * f + k];
        pos.set([P[3 * v], P[3 * v + 1], P[3 * v + 2]], 9 * f + 3 * k);
      }
    }
    const geom = new THREE.BufferGeometry();
    geom.setAttribute("position", new THREE.BufferAttribute(pos, 3));
    geom.setAttribute("color", new THREE.BufferAttribute(new Float32Array(nTri * 9), 3));
    geom.computeVertexNormals();
    geom.computeBoundingBox();
    geom.computeBoundingSphere();
    this.box = geom.boundingBox.clone();
    const material = new THREE.MeshLambertMaterial({
      vertexColors: true,
      side: THREE.DoubleSide,
      clippingPlanes: [],
      polygonOffset: true,
      polygonOffsetFactor: 1,
      polygonOffsetUnits: 1,
    });
    this.surfaceMesh = new THREE.Mesh(geom, material);
    this.group.add(this.surfaceMesh);

    const edges = new THREE.BufferGeometry();
    edges.setAttribute("position", new THREE.BufferAttribute(sharpEdges(P, T), 3));
    this.edgeLines = new THREE.LineSegments(
      edges,
      new THREE.LineBasicMaterial({ color: 0x111111, clippingPlanes: [] }),
    );
    this.edgeLines.visible = this.showEdges;
    this.group.add(this.edgeLines);

    this.cutMesh = new THREE.Mesh(
      new THREE.BufferGeometry(),
      new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.DoubleSide }),
    );
    this.cutLines = new THREE.LineSegments(
      new THREE.BufferGeometry(),
      new THREE.LineBasicMaterial({ color: 0x333333 }),
    );
    this.group.add(this.cutMesh, this.cutLines);

    this.canvas.dataset.triangles = String(nTri);
    this.canvas.dataset.sharpEdges = String(edges.attributes.position.count / 2);
    this.applyColors();
    this.frame();
    this.updateClip();
  }

  /** Put the camera where the whole mesh is in view (and remember that as the reset view). */
  frame() {
    const sphere = this.surfaceMesh.geometry.boundingSphere;
    const r = sphere.radius || 1;
    const dist = r / Math.sin((this.camera.fov * Math.PI) / 360) * 1.15;
    this.camera.near = dist / 100;
    this.camera.far = dist * 10;
    this.camera.updateProjectionMatrix();
    const dir = new THREE.Vector3(1.0, -1.6, 1.1).normalize();
    this.camera.up.set(0, 0, 1);
    this.camera.position.copy(sphere.center).addScaledVector(dir, dist);
    this.controls.target.copy(sphere.center);
    this.controls.minDistance = r * 0.05;
    this.controls.maxDistance = dist * 5;
    this.controls.update();
    this.controls.saveState();
    this.render();
  }

  resetView() {
    if (!this.surfaceMesh) return;
    this.controls.reset();
    this.render();
  }

  setColorBy(mode) {
    this.colorBy = mode;
    if (this.surface) this.applyColors();
  }

  applyColors() {
    const s = this.surface;
    const colors = this.surfaceMesh.geometry.attributes.color;
    const c = new THREE.Color();
    const nTri = s.triangles.length / 3;
    const mins = s.quality?.tet_min_dihedral_deg || [];
    const shape = s.quality?.triangle_shape || [];
    for (let f = 0; f < nTri; f++) {
      if (this.colorBy === "quality") rampColor((mins[f] ?? 0) / QUALITY_FULL_DEG, c);
      else if (this.colorBy === "shape") rampColor(shape[f] ?? 0, c);
      else c.set(tagColor(s.tags[f]));
      for (let k = 0; k < 3; k++) colors.setXYZ(3 * f + k, c.r, c.g, c.b);
    }
    colors.needsUpdate = true;
    this.render();
  }

  setEdges(on) {
    this.showEdges = on;
    if (this.edgeLines) this.edgeLines.visible = on;
    this.render();
  }

  setClip(options) {
    Object.assign(this.clip, options);
    this.updateClip();
  }

  updateClip() {
    if (!this.surfaceMesh) return;
    const { on, axis, t } = this.clip;
    const a = AXES[axis] ?? 2;
    const lo = this.box.min.getComponent(a);
    const hi = this.box.max.getComponent(a);
    const at = lo + (hi - lo) * t;
    const normal = new THREE.Vector3();
    normal.setComponent(a, -1);
    this.plane.set(normal, at); // keeps coordinate <= at
    const planes = on ? [this.plane] : [];
    this.surfaceMesh.material.clippingPlanes = planes;
    this.edgeLines.material.clippingPlanes = planes;
    this.surfaceMesh.material.needsUpdate = true;
    this.edgeLines.material.needsUpdate = true;
    const cut = on && this.volume ? cutTets(this.volume, a, at) : null;
    this.cutMesh.geometry.dispose();
    this.cutLines.geometry.dispose();
    this.cutMesh.geometry = new THREE.BufferGeometry();
    this.cutLines.geometry = new THREE.BufferGeometry();
    if (cut && cut.count) {
      this.cutMesh.geometry.setAttribute("position", new THREE.BufferAttribute(cut.faces, 3));
      this.cutMesh.geometry.setAttribute("color", new THREE.BufferAttribute(cut.colors, 3));
      this.cutMesh.geometry.computeVertexNormals();
      this.cutLines.geometry.setAttribute("position", new THREE.BufferAttribute(cut.edges, 3));
    }
    this.canvas.dataset.cutTets = String(cut ? cut.count : 0);
    this.render();
  }

  onKey(ev) {
    if (!this.surfaceMesh) return;
    const step = Math.PI / 18;
    const offset = this.camera.position.clone().sub(this.controls.target);
    const sph = new THREE.Spherical();
    // OrbitControls orbits about camera.up; rotate in that frame (z up)
    const toY = new THREE.Quaternion().setFromUnitVectors(this.camera.up, new THREE.Vector3(0, 1, 0));
    offset.applyQuaternion(toY);
    sph.setFromVector3(offset);
    let handled = true;
    switch (ev.key) {
      case "ArrowLeft": sph.theta -= step; break;
      case "ArrowRight": sph.theta += step; break;
      case "ArrowUp": sph.phi = Math.max(0.05, sph.phi - step); break;
      case "ArrowDown": sph.phi = Math.min(Math.PI - 0.05, sph.phi + step); break;
      case "+": case "=": sph.radius *= 0.85; break;
      case "-": case "_": sph.radius /= 0.85; break;
      case "r": case "R": case "Home": this.resetView(); ev.preventDefault(); return;
      default: handled = false;
    }
    if (!handled) return;
    ev.preventDefault();
    offset.setFromSpherical(sph).applyQuaternion(toY.invert());
    this.camera.position.copy(this.controls.target).add(offset);
    this.controls.update();
    this.render();
  }
}

/** Segments (flat xyz pairs) of the edges where the surface turns by SHARP_DEG or more. */
export function sharpEdges(P, T) {
  const nTri = T.length / 3;
  const normals = new Float64Array(nTri * 3);
  for (let f = 0; f < nTri; f++) {
    const [a, b, c] = [T[3 * f], T[3 * f + 1], T[3 * f + 2]];
    const ux = P[3 * b] - P[3 * a], uy = P[3 * b + 1] - P[3 * a + 1], uz = P[3 * b + 2] - P[3 * a + 2];
    const vx = P[3 * c] - P[3 * a], vy = P[3 * c + 1] - P[3 * a + 1], vz = P[3 * c + 2] - P[3 * a + 2];
    let nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    const len = Math.hypot(nx, ny, nz) || 1;
    normals[3 * f] = nx / len; normals[3 * f + 1] = ny / len; normals[3 * f + 2] = nz / len;
  }
  const cosSharp = Math.cos((SHARP_DEG * Math.PI) / 180);
  const first = new Map();
  const out = [];
  const nVert = P.length / 3;
  for (let f = 0; f < nTri; f++) {
    for (let k = 0; k < 3; k++) {
      const i = T[3 * f + k];
      const j = T[3 * f + ((k + 1) % 3)];
      const key = Math.min(i, j) * nVert + Math.max(i, j);
      const g = first.get(key);
      if (g === undefined) {
        first.set(key, f);
        continue;
      }
      const dot = normals[3 * f] * normals[3 * g] + normals[3 * f + 1] * normals[3 * g + 1]
        + normals[3 * f + 2] * normals[3 * g + 2];
      if (dot < cosSharp) {
        out.push(P[3 * i], P[3 * i + 1], P[3 * i + 2], P[3 * j], P[3 * j + 1], P[3 * j + 2]);
      }
    }
  }
  return new Float32Array(out);
}

const TET_FACES = [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]];
const TET_EDGES = [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]];

/** The tets with vertices on both sides of `coordinate[axis] = at`: their faces, colored by
 * their minimum dihedral angle, and their edges. */
export function cutTets(volume, axis, at) {
  const P = volume.positions;
  const K = volume.tets;
  const q = volume.tet_min_dihedral_deg || [];
  const picked = [];
  for (let t = 0; t < K.length / 4; t++) {
    let below = false;
    let above = false;
    for (let k = 0; k < 4; k++) {
      const c = P[3 * K[4 * t + k] + axis];
      if (c <= at) below = true;
      else above = true;
    }
    if (below && above) picked.push(t);
  }
  const faces = new Float32Array(picked.length * 36);
  const colors = new Float32Array(picked.length * 36);
  const edges = new Float32Array(picked.length * 36);
  const c = new THREE.Color();
  picked.forEach((t, n) => {
    rampColor((q[t] ?? 0) / QUALITY_FULL_DEG, c);
    TET_FACES.forEach((face, fi) => {
      face.forEach((corner, ci) => {
        const v = K[4 * t + corner];
        const o = n * 36 + fi * 9 + ci * 3;
        faces.set([P[3 * v], P[3 * v + 1], P[3 * v + 2]], o);
        colors.set([c.r, c.g, c.b], o);
      });
    });
    TET_EDGES.forEach(([i, j], ei) => {
      const a = K[4 * t + i];
      const b = K[4 * t + j];
      edges.set([P[3 * a], P[3 * a + 1], P[3 * a + 2], P[3 * b], P[3 * b + 1], P[3 * b + 2]], n * 36 + ei * 6);
    });
  });
  return { count: picked.length, faces, colors, edges };
}
