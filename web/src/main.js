// The page of `neuralmls view`: the asset (three.js's loaders, or plain buffers the server
// made from any format), the rig's control points as handles with a transform gizmo, and
// the deformation computed here by onnxruntime-web from the rig's portable graphs
// (`neuralmls export`). Everything it loads comes from its own folder (view.json names it).
//
// Vertex order: deformation runs on the asset's points as the runtime reads them
// (mesh.bin, what `positions()` returns); each displayed vertex (OBJLoader's one per face
// corner, glTF primitives under their nodes) is mapped to the asset point at its position
// once, and gathered from the deformed points at each update. Normals follow each point's
// linear map (n' ∝ cof(L) n), which the MLS graph gives.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { TransformControls } from "three/addons/controls/TransformControls.js";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { MTLLoader } from "three/addons/loaders/MTLLoader.js";
import { OBJLoader } from "three/addons/loaders/OBJLoader.js";
import { PLYLoader } from "three/addons/loaders/PLYLoader.js";
import { CSS2DObject, CSS2DRenderer } from "three/addons/renderers/CSS2DRenderer.js";

import { sha256 } from "./sha256.js";

const $ = (id) => document.getElementById(id);
const BLANK_PNG = "data:image/png;base64,iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mP8/5+hHgAHggJ/PchI7wAAAABJRU5ErkJggg==";
const WARM_RUNS = 8, WARM_MS = 2500; // poses run before the page is ready (worker.js: warm)
const MATCH_TOLERANCE = 1e-6; // of the diagonal: a displayed vertex is the asset point there

// ------------------------------------------------------------------ page API (tests, bench)
const timings = { ready: null, pose: [], temperature: [], mode: [], weights: null, steps: {}, phases: {} };
let readyResolve, readyReject;
const api = {
  ready: new Promise((res, rej) => { readyResolve = res; readyReject = rej; }),
  timings,
};
window.neuralmls = api;
api.ready.catch(() => {}); // reported on the page and the console by fail()

function fail(err) {
  const text = err && err.message ? err.message : String(err);
  $("progress-text").textContent = "error: " + text;
  $("note").textContent = "error: " + text;
  console.error("neuralmls view: " + text);
  document.body.classList.add("failed");
  readyReject(err);
}

function progress(label, fraction) {
  $("progress-text").textContent = label;
  $("progress-fill").style.width = `${Math.round(100 * Math.max(0, Math.min(1, fraction)))}%`;
}


async function fetchBytes(url, expectSha) {
  const res = await fetch(url);
  if (!res.ok) throw new Error(`${url}: ${res.status} ${res.statusText}`);
  const bytes = new Uint8Array(await res.arrayBuffer());
  if (expectSha) {
    const got = await sha256(bytes);
    if (got !== expectSha) throw new Error(`${url}: checksum mismatch (sha256 ${got}, expected ${expectSha})`);
  }
  return bytes;
}

// ------------------------------------------------------------------ state
let meta, n, k, restPoints, triangles, diag;
let temperature, mode;
let pool = null, weightsAt = null, preparedMode = null;
let deformed = null, linear = null, weightsCache = null, cofactors = null;
const spare = []; // per worker: its last pose's arrays, to fill again
let scene, camera, renderer, labels, orbit, gizmo, displays = [], displayNote = "";
const handles = [];
let selected = -1;
let heatOn = false;

function render() {
  renderer.render(scene, camera);
  labels.render(scene, camera);
}

// ------------------------------------------------------------------ workers
// The graphs run in a few workers (worker.js), each onnxruntime-web with one wasm thread on
// a contiguous slice of the points: the graphs are per point, so the slices run in
// parallel on separate cores and give what one run over all points gives. The page thread
// only draws and handles events.
function workerCount() {
  const asked = Number(new URLSearchParams(location.search).get("workers"));
  const cores = navigator.hardwareConcurrency || 1;
  // ?workers=N (at most 16) or one per core up to 4, and no more than one per 4096 points
  const count = asked >= 1 ? Math.min(Math.floor(asked), 16) : Math.min(4, cores, Math.ceil(n / 4096));
  return Math.max(1, Math.min(count, n));
}

function makePool(count) {
  const done = new Array(count).fill(0);
  const workers = [];
  for (let i = 0; i < count; i++) {
    const worker = new Worker(new URL("worker.js", import.meta.url), { type: "module" });
    const waiting = new Map();
    let next = 0;
    const stop = (err) => { for (const w of waiting.values()) w.reject(err); waiting.clear(); };
    worker.onmessage = (e) => {
      const m = e.data;
      if (m.progress !== undefined) {
        done[i] = m.progress;
        const sum = done.reduce((a, b) => a + b, 0);
        progress(`weights: ${sum} / ${n} points`, sum / n);
        return;
      }
      const w = waiting.get(m.id);
      waiting.delete(m.id);
      if (m.ok) w.resolve(m.result); else w.reject(new Error(m.error));
    };
    worker.onerror = (e) => { e.preventDefault(); stop(new Error(`a worker failed: ${e.message || "it did not start"}`)); };
    worker.onmessageerror = () => stop(new Error("a worker's message could not be read"));
    workers.push((op, args, transfer = []) => new Promise((resolve, reject) => {
      const id = next++;
      waiting.set(id, { resolve, reject });
      worker.postMessage({ id, op, args }, transfer);
    }));
  }
  const cuts = Array.from({ length: count + 1 }, (_, i) => Math.round((i * n) / count));
  return {
    count, cuts,
    // op on every worker; argsOf(i, start, end) -> [args, transfer]
    all: (op, argsOf = () => [{}]) => Promise.all(workers.map((call, i) => call(op, ...argsOf(i, cuts[i], cuts[i + 1])))),
  };
}

async function startPool() {
  const keys = [...meta.modes.flatMap((m) => [`prepare_${m}`, `pose_${m}`]), ...(meta.logits ? [] : ["weights"])];
  const graphs = {};
  await Promise.all(keys.map(async (key) => {
    const g = meta.graphs[key];
    if (!g) throw new Error(`the view holds no graph '${key}'`);
    graphs[key] = await fetchBytes(g.file, g.sha256);
  }));
  pool = makePool(workerCount());
  const base = new URL("ort/", import.meta.url).href;
  await pool.all("init", () => [{ ortUrl: base + "ort.wasm.min.mjs", wasmPaths: base, graphs, k,
                                  mode: meta.defaults.mode, chunk: meta.chunk_points,
                                  mlsChunk: meta.mls_chunk_points }]);
}

// ------------------------------------------------------------------ weights (logits)
async function loadWeights() {
  let logits = null;
  if (meta.logits) {
    progress("loading the precomputed weights", 0.5);
    const bytes = await fetchBytes(meta.logits.file, meta.logits.sha256);
    if (bytes.byteLength !== 4 * n * k) throw new Error(`${meta.logits.file}: ${bytes.byteLength} bytes, expected ${4 * n * k}`);
    logits = new Float32Array(bytes.buffer, bytes.byteOffset, n * k);
  } else {
    progress(`weights: 0 / ${n} points`, 0);
  }
  await pool.all("load", (i, a, b) => {
    const pts = restPoints.slice(3 * a, 3 * b), lg = logits ? logits.slice(k * a, k * b) : null;
    return [{ points: pts, logits: lg }, lg ? [pts.buffer, lg.buffer] : [pts.buffer]];
  });
}

// ------------------------------------------------------------------ deformation
function targetArray() {
  const t = new Float32Array(3 * k);
  handles.forEach((h, i) => { t[3 * i] = h.position.x; t[3 * i + 1] = h.position.y; t[3 * i + 2] = h.position.z; });
  return t;
}

async function deformNow() {
  const tw = performance.now();
  if (weightsAt !== temperature || preparedMode !== mode) { // once per temperature and mode
    const t = temperature, m = mode;
    await pool.all("prepare", () => [{ temperature: t, mode: m }]);
    if (weightsAt !== t) weightsCache = null;
    weightsAt = t; preparedMode = m;
    phase("weights", performance.now() - tw);
  }
  const tg = performance.now();
  const targets = targetArray();
  const parts = await pool.all("pose", (i) => {
    const back = spare[i]; // the arrays this worker filled last time, handed back to it
    spare[i] = null;
    return back ? [{ targets, mode, ...back }, [back.deformed.buffer, back.linear.buffer]] : [{ targets, mode }];
  });
  if (!deformed) { deformed = new Float32Array(3 * n); linear = new Float32Array(9 * n); }
  parts.forEach((r, i) => {
    deformed.set(r.deformed, 3 * pool.cuts[i]);
    linear.set(r.linear, 9 * pool.cuts[i]);
    spare[i] = r;
  });
  const tu = performance.now();
  upload();
  phase("graph", tu - tg);
  phase("upload", performance.now() - tu);
}

function phase(name, ms) {
  (timings.phases[name] ?? (timings.phases[name] = [])).push(ms);
}

function upload() {
  // cof(L) per asset point (det(L) L^-T: the normal map up to scale, sign kept)
  const cof = cofactors ?? (cofactors = new Float32Array(9 * n));
  for (let p = 0; p < n; p++) {
    const o = 9 * p, a = linear[o], b = linear[o + 1], c = linear[o + 2], d = linear[o + 3],
      e = linear[o + 4], f = linear[o + 5], g = linear[o + 6], h = linear[o + 7], i = linear[o + 8];
    let r0 = e * i - f * h, r1 = f * g - d * i, r2 = d * h - e * g;
    let r3 = c * h - b * i, r4 = a * i - c * g, r5 = b * g - a * h;
    let r6 = b * f - c * e, r7 = c * d - a * f, r8 = a * e - b * d;
    const det = a * r0 + b * r1 + c * r2;
    if (det < 0) { r0 = -r0; r1 = -r1; r2 = -r2; r3 = -r3; r4 = -r4; r5 = -r5; r6 = -r6; r7 = -r7; r8 = -r8; }
    cof[o] = r0; cof[o + 1] = r1; cof[o + 2] = r2; cof[o + 3] = r3; cof[o + 4] = r4;
    cof[o + 5] = r5; cof[o + 6] = r6; cof[o + 7] = r7; cof[o + 8] = r8;
  }
  for (const d of displays) {
    const pos = d.position.array, map = d.map;
    for (let j = 0; j < map.length; j++) {
      const s = 3 * map[j];
      pos[3 * j] = deformed[s]; pos[3 * j + 1] = deformed[s + 1]; pos[3 * j + 2] = deformed[s + 2];
    }
    d.position.needsUpdate = true;
    if (d.normal) {
      const nrm = d.normal.array, rest = d.restNormal;
      for (let j = 0; j < map.length; j++) {
        const o = 9 * map[j], x = rest[3 * j], y = rest[3 * j + 1], z = rest[3 * j + 2];
        // n' = cof(L) n with cof(L) = det(L) L^-T stored row-major as its transpose's rows
        const nx = cof[o] * x + cof[o + 3] * y + cof[o + 6] * z;
        const ny = cof[o + 1] * x + cof[o + 4] * y + cof[o + 7] * z;
        const nz = cof[o + 2] * x + cof[o + 5] * y + cof[o + 8] * z;
        const l2 = nx * nx + ny * ny + nz * nz, len = l2 > 0 ? Math.sqrt(l2) : 1;
        nrm[3 * j] = nx / len; nrm[3 * j + 1] = ny / len; nrm[3 * j + 2] = nz / len;
      }
      d.normal.needsUpdate = true;
    }
    d.object.geometry.computeBoundingSphere();
  }
}

// One update at a time; events that come while one runs are served by the next run,
// timed from the first of them until the new positions are drawn (gl.finish).
let pending = null, running = null;
function requestUpdate(kind, t0 = performance.now()) {
  if (!pending) pending = { kinds: new Set(), t0, waiters: [] };
  pending.kinds.add(kind);
  const done = new Promise((r) => pending.waiters.push(r));
  if (!running) running = runUpdates();
  return done;
}

async function runUpdates() {
  try {
    while (pending) {
      const job = pending;
      pending = null;
      await deformNow();
      if (heatOn) await paintHeat();
      const tr = performance.now();
      render();
      renderer.getContext().finish();
      phase("draw", performance.now() - tr);
      const dt = performance.now() - job.t0;
      for (const kind of job.kinds) (timings[kind] ?? (timings[kind] = [])).push(dt);
      showStatus(dt);
      job.waiters.forEach((r) => r());
    }
  } catch (err) {
    fail(err);
  } finally {
    running = null;
  }
}

function showStatus(dt) {
  $("status").textContent = `${n} points, ${k} control points\n` +
    `last update ${dt.toFixed(1)} ms (${pool.count} worker${pool.count > 1 ? "s" : ""}, one wasm thread each)` +
    (meta.logits ? "\nweights: precomputed logits" : "\nweights: network run in the page");
}

// ------------------------------------------------------------------ heat map
async function selectedWeights() {
  if (weightsCache && weightsCache.t === weightsAt) return weightsCache.w;
  const t = weightsAt;
  const parts = await pool.all("getWeights");
  const w = new Float32Array(n * k);
  parts.forEach((r, i) => w.set(r.weights, k * pool.cuts[i]));
  weightsCache = { t, w };
  return w;
}

const RAMP = [[0.05, 0.03, 0.53], [0.42, 0.0, 0.66], [0.8, 0.28, 0.47], [0.99, 0.58, 0.25], [0.94, 0.98, 0.13]];
function ramp(v, out, o) {
  const x = Math.max(0, Math.min(1, v)) * (RAMP.length - 1);
  const i = Math.min(RAMP.length - 2, Math.floor(x)), f = x - i;
  for (let c = 0; c < 3; c++) out[o + c] = RAMP[i][c] * (1 - f) + RAMP[i + 1][c] * f;
}

async function paintHeat() {
  const w = await selectedWeights();
  const cp = Math.max(0, selected);
  for (const d of displays) {
    const map = d.map;
    const colors = new Float32Array(3 * map.length);
    for (let j = 0; j < map.length; j++) ramp(w[k * map[j] + cp], colors, 3 * j);
    d.object.geometry.setAttribute("color", new THREE.BufferAttribute(colors, 3));
    d.object.material = d.heatMaterial;
  }
  timings.weights = { cp, temperature };
}

function clearHeat() {
  for (const d of displays) {
    if (d.restColor) d.object.geometry.setAttribute("color", d.restColor);
    else d.object.geometry.deleteAttribute("color");
    d.object.material = d.material;
  }
}

// ------------------------------------------------------------------ display
// A hash grid of the asset's points (numeric keys; collisions only cost a distance test).
const cellKey = (x, y, z) => (Math.imul(x, 73856093) ^ Math.imul(y, 19349663) ^ Math.imul(z, 83492791)) >>> 0;

function pointGrid(points, cell) {
  const grid = new Map();
  for (let p = 0; p < points.length / 3; p++) {
    const kk = cellKey(Math.floor(points[3 * p] / cell), Math.floor(points[3 * p + 1] / cell), Math.floor(points[3 * p + 2] / cell));
    const list = grid.get(kk);
    if (list) list.push(p); else grid.set(kk, [p]);
  }
  return { grid, cell };
}

function nearestIn(list, x, y, z, best) {
  if (!list) return;
  for (const p of list) {
    const ex = restPoints[3 * p] - x, ey = restPoints[3 * p + 1] - y, ez = restPoints[3 * p + 2] - z;
    const d2 = ex * ex + ey * ey + ez * ez;
    if (d2 <= best[1]) { best[1] = d2; best[0] = p; }
  }
}

// the asset point within tol of (x, y, z) (the nearest), or -1; the grid's cell is > tol,
// so the point's own cell and its 26 neighbours hold every candidate
function nearest(g, x, y, z, tol) {
  const cx = Math.floor(x / g.cell), cy = Math.floor(y / g.cell), cz = Math.floor(z / g.cell);
  const best = [-1, tol * tol];
  nearestIn(g.grid.get(cellKey(cx, cy, cz)), x, y, z, best);
  if (best[0] >= 0 && best[1] === 0) return best[0];
  for (let dx = -1; dx <= 1; dx++) for (let dy = -1; dy <= 1; dy++) for (let dz = -1; dz <= 1; dz++) {
    if (dx || dy || dz) nearestIn(g.grid.get(cellKey(cx + dx, cy + dy, cz + dz)), x, y, z, best);
  }
  return best[0];
}

// Bake each mesh's world transform into its geometry, map its vertices to asset points.
function mapObjects(root) {
  root.updateMatrixWorld(true);
  const found = [];
  root.traverse((o) => { if (o.isMesh || o.isPoints) found.push(o); });
  if (!found.length) throw new Error("the file shows no mesh");
  const g = pointGrid(restPoints, Math.max(diag * 1e-4, 1e-12));
  const tol = MATCH_TOLERANCE * diag;
  const out = [];
  for (const o of found) {
    if (o.isSkinnedMesh || o.morphTargetInfluences?.length) throw new Error("skinned or morphed meshes are shown as plain buffers");
    const geom = o.geometry.clone();
    geom.applyMatrix4(o.matrixWorld);
    for (const name of Object.keys(geom.morphAttributes)) delete geom.morphAttributes[name];
    const pos = geom.getAttribute("position");
    if (pos.isInterleavedBufferAttribute || pos.itemSize !== 3) throw new Error("interleaved positions");
    const map = new Int32Array(pos.count);
    for (let j = 0; j < pos.count; j++) {
      const p = nearest(g, pos.getX(j), pos.getY(j), pos.getZ(j), tol);
      if (p < 0) throw new Error(`a shown vertex is at no asset point (${o.name || o.type} #${j})`);
      map[j] = p;
    }
    out.push({ source: o, geom, map });
  }
  return out;
}

function plainBuffers() {
  const geom = new THREE.BufferGeometry();
  geom.setAttribute("position", new THREE.BufferAttribute(restPoints.slice(), 3));
  const map = new Int32Array(n).map((_, i) => i);
  if (triangles.length) {
    geom.setIndex(new THREE.BufferAttribute(triangles, 1));
    geom.computeVertexNormals();
    const mesh = new THREE.Mesh(geom, new THREE.MeshStandardMaterial({ color: 0xb8bcc4, roughness: 0.6, side: THREE.DoubleSide }));
    return [{ object: mesh, map }];
  }
  const size = diag * 0.004;
  return [{ object: new THREE.Points(geom, new THREE.PointsMaterial({ color: 0xb8bcc4, size })), map }];
}

function manager() {
  const m = new THREE.LoadingManager();
  const served = new Set(meta.asset.display.files ?? []);
  // a texture or material the asset names but the view does not hold shows blank
  m.setURLModifier((url) => {
    if (url.startsWith("data:") || url.startsWith("blob:")) return url;
    const rel = new URL(url, location.href).pathname.replace(/^.*?\/asset\//, "asset/");
    return served.has(decodeURIComponent(rel)) ? url : BLANK_PNG;
  });
  return m;
}

async function loadShown() {
  const d = meta.asset.display;
  const mgr = manager();
  if (d.kind === "obj") {
    const loader = new OBJLoader(mgr);
    if (d.materials?.length) {
      const mtl = new MTLLoader(mgr);
      mtl.setPath("asset/");
      let creator = null;
      for (const file of d.materials) {
        const c = mtl.parse(new TextDecoder().decode(await fetchBytes(file)), "asset/");
        if (!creator) creator = c; else Object.assign(creator.materialsInfo, c.materialsInfo);
      }
      creator.setManager?.(mgr);
      creator.preload();
      loader.setMaterials(creator);
    }
    return loader.parse(new TextDecoder().decode(await fetchBytes(d.file)));
  }
  if (d.kind === "ply") {
    const geom = new PLYLoader(mgr).parse((await fetchBytes(d.file)).buffer);
    const colors = geom.hasAttribute("color");
    const group = new THREE.Group();
    group.add(geom.index || !triangles.length
      ? (geom.index ? new THREE.Mesh(geom, new THREE.MeshStandardMaterial({ vertexColors: colors, color: colors ? 0xffffff : 0xb8bcc4, side: THREE.DoubleSide }))
                    : new THREE.Points(geom, new THREE.PointsMaterial({ vertexColors: colors, size: diag * 0.004 })))
      : new THREE.Points(geom, new THREE.PointsMaterial({ vertexColors: colors, size: diag * 0.004 })));
    return group;
  }
  if (d.kind === "gltf") {
    const gltf = await new GLTFLoader(mgr).loadAsync(d.file);
    return gltf.scene;
  }
  return null;
}

async function buildDisplay(root) {
  let parts = null;
  try {
    const shown = await loadShown();
    if (shown) {
      parts = mapObjects(shown).map(({ source, geom, map }) => {
        const obj = source.isPoints ? new THREE.Points(geom, source.material) : new THREE.Mesh(geom, source.material);
        return { object: obj, map };
      });
    }
  } catch (err) {
    displayNote = `shown as plain buffers (${err.message || err})`;
    console.warn("neuralmls view: " + displayNote);
    parts = null;
  }
  if (!parts) parts = plainBuffers();
  displays = parts.map(({ object, map }) => {
    const geom = object.geometry;
    if (object.isMesh && !geom.hasAttribute("normal")) geom.computeVertexNormals();
    const position = geom.getAttribute("position");
    position.setUsage(THREE.DynamicDrawUsage);
    const normal = object.isMesh ? geom.getAttribute("normal") : null;
    normal?.setUsage(THREE.DynamicDrawUsage);
    const heatMaterial = object.isPoints
      ? new THREE.PointsMaterial({ vertexColors: true, size: object.material.size ?? diag * 0.004 })
      : new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.DoubleSide });
    root.add(object);
    return { object, map, position, normal, restNormal: normal ? Float32Array.from(normal.array) : null,
             material: object.material, heatMaterial, restColor: geom.getAttribute("color") ?? null };
  });
}

// ------------------------------------------------------------------ handles
function makeHandles() {
  const r = 0.012 * diag;
  const geo = new THREE.SphereGeometry(r, 16, 12);
  meta.control_points.names.forEach((name, i) => {
    const mat = new THREE.MeshBasicMaterial({ color: 0x3fa7ff, depthTest: false, transparent: true, opacity: 0.9 });
    const h = new THREE.Mesh(geo, mat);
    h.renderOrder = 10;
    h.name = name;
    h.userData.index = i;
    h.position.fromArray(meta.control_points.positions[i]);
    const div = document.createElement("div");
    div.className = "cp-label";
    div.textContent = name;
    const label = new CSS2DObject(div);
    label.position.set(0, 1.8 * r, 0);
    h.add(label);
    h.userData.label = div;
    scene.add(h);
    handles.push(h);
    const opt = document.createElement("option");
    opt.value = String(i); opt.textContent = name;
    $("cp").appendChild(opt);
  });
}

function select(i) {
  selected = i;
  handles.forEach((h, j) => {
    h.material.color.set(j === i ? 0xff8a2b : 0x3fa7ff);
    h.userData.label.classList.toggle("selected", j === i);
  });
  $("cp").value = String(i);
  if (i >= 0) gizmo.attach(handles[i]); else gizmo.detach();
  if (heatOn) paintHeat().then(render).catch(fail);
  render();
}

function setTargets(list) {
  list.forEach((p, i) => handles[i].position.set(p[0], p[1], p[2]));
}

// ------------------------------------------------------------------ poses (files)
function resolvePose(d, where) {
  const names = meta.control_points.names, rest = meta.control_points.positions;
  const index = new Map(names.map((nm, i) => [nm, i]));
  const targets = rest.map((p) => p.slice());
  const vec = (v, what) => {
    if (!Array.isArray(v) || v.length !== 3 || !v.every((x) => typeof x === "number" && Number.isFinite(x)))
      throw new Error(`${where}: ${what} is not [x, y, z]`);
    return v;
  };
  if (Array.isArray(d.targets)) {
    if (d.targets.length !== names.length) throw new Error(`${where}: lists ${d.targets.length} targets, the rig has ${names.length} control points`);
    d.targets.forEach((v, i) => { targets[i] = vec(v, `targets[${i}]`).slice(); });
  }
  for (const kind of ["targets", "offsets"]) {
    const table = d[kind];
    if (!table || Array.isArray(table)) continue;
    if (typeof table !== "object") throw new Error(`${where}: '${kind}' must map control-point names to [x, y, z]`);
    for (const [nm, v] of Object.entries(table)) {
      if (!index.has(nm)) throw new Error(`${where}: unknown control point '${nm}' (known: ${names.join(", ")})`);
      const i = index.get(nm), p = vec(v, `${kind}['${nm}']`);
      targets[i] = kind === "targets" ? p.slice() : [rest[i][0] + p[0], rest[i][1] + p[1], rest[i][2] + p[2]];
    }
  }
  return targets;
}

function poseList(doc, where) {
  if (!doc || typeof doc !== "object" || Array.isArray(doc)) throw new Error(`${where}: not a deformation file (a JSON object)`);
  if (doc.targets || doc.offsets) return [{ name: doc.name ?? "deformation", doc }];
  if (!Array.isArray(doc.deformations) || !doc.deformations.length) throw new Error(`${where}: holds no deformations`);
  return doc.deformations.map((d, i) => ({ name: d?.name ?? `deformation ${i + 1}`, doc: d }));
}

let picked = [];
function applyPose(name, targets, where) {
  setTargets(targets);
  $("pose-name").value = name;
  $("note").textContent = where ? `loaded '${name}' from ${where}` : "";
  return requestUpdate("pose");
}

async function loadPoseText(text, fileName) {
  let doc;
  try { doc = JSON.parse(text); } catch (err) { throw new Error(`${fileName}: malformed JSON (${err.message})`); }
  const list = poseList(doc, fileName);
  picked = list.map((p) => ({ name: p.name, targets: resolvePose(p.doc, `${fileName}: '${p.name}'`) }));
  if (picked.length === 1) { $("picker").classList.remove("open"); return applyPose(picked[0].name, picked[0].targets, fileName); }
  const sel = $("pick-name");
  sel.innerHTML = "";
  picked.forEach((p, i) => { const o = document.createElement("option"); o.value = String(i); o.textContent = p.name; sel.appendChild(o); });
  $("picker").classList.add("open");
  $("picker").dataset.file = fileName;
  $("note").textContent = `${fileName} holds ${picked.length} deformations: pick one`;
}

function poseDocument(name) {
  const names = meta.control_points.names;
  const targets = {};
  // the float32 values the page deformed with, exactly (JSON keeps them as doubles)
  handles.forEach((h, i) => { targets[names[i]] = [Math.fround(h.position.x), Math.fround(h.position.y), Math.fround(h.position.z)]; });
  return {
    asset: meta.asset.name,
    control_points: names.map((nm, i) => ({ name: nm, position: meta.control_points.positions[i] })),
    deformations: [{ name, targets }],
    temperature: Math.fround(temperature), mode,
    rig_sha256: meta.rig.sha256,
    command: `neuralmls deform ${meta.rig.file} ${meta.asset.name} -d ${name}.json:${name} -t ${Math.fround(temperature)} --mode ${mode} -o OUTPUT`,
  };
}

function savePose() {
  const name = ($("pose-name").value || "pose").trim() || "pose";
  const blob = new Blob([JSON.stringify(poseDocument(name), null, 2) + "\n"], { type: "application/json" });
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = `${name.replace(/[^\w.-]+/g, "_")}.json`;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 1000);
}

// ------------------------------------------------------------------ temperature UI
function setTemperatureUI(t) {
  $("temperature").value = String(Math.log10(t));
  $("t-value").textContent = t.toPrecision(3);
}

// ------------------------------------------------------------------ start
async function start() {
  const t0 = performance.now();
  progress("loading the view", 0.02);
  meta = JSON.parse(new TextDecoder().decode(await fetchBytes("view.json")));
  $("title").textContent = `${meta.asset.name} · ${meta.rig.file}`;
  n = meta.asset.points; k = meta.control_points.names.length;
  progress("loading onnxruntime-web", 0.05);
  // onnxruntime-web's workers and their sessions (the wasm compile) start while the asset loads
  const poolReady = startPool();
  poolReady.catch(() => {}); // awaited below, where a failure is reported
  progress("loading the asset", 0.1);
  const mesh = await fetchBytes(meta.mesh.file, meta.mesh.sha256);
  restPoints = new Float32Array(mesh.buffer, mesh.byteOffset, 3 * n).slice();
  triangles = new Uint32Array(mesh.buffer.slice(mesh.byteOffset + 12 * n, mesh.byteOffset + 12 * n + 12 * meta.asset.triangles));
  diag = meta.asset.diagonal;
  timings.steps.fetched = performance.now() - t0;

  const view = $("view");
  renderer = new THREE.WebGLRenderer({ antialias: n <= 20000, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  renderer.setSize(view.clientWidth, view.clientHeight);
  view.appendChild(renderer.domElement);
  labels = new CSS2DRenderer();
  labels.setSize(view.clientWidth, view.clientHeight);
  labels.domElement.style.cssText = "position:absolute;top:0;left:0;pointer-events:none";
  view.appendChild(labels.domElement);
  scene = new THREE.Scene();
  scene.background = new THREE.Color(0x20242a);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x404850, 1.2));
  const sun = new THREE.DirectionalLight(0xffffff, 1.6);
  sun.position.set(1, 2, 1.5);
  scene.add(sun);
  const box = new THREE.Box3().setFromBufferAttribute(new THREE.BufferAttribute(restPoints, 3));
  const center = box.getCenter(new THREE.Vector3());
  camera = new THREE.PerspectiveCamera(40, view.clientWidth / view.clientHeight, diag * 0.01, diag * 20);
  camera.position.copy(center).add(new THREE.Vector3(0.55, 0.45, 0.95).multiplyScalar(1.35 * diag));
  orbit = new OrbitControls(camera, renderer.domElement);
  orbit.target.copy(center);
  orbit.update();
  orbit.addEventListener("change", render);

  progress("showing the asset", 0.2);
  const root = new THREE.Group();
  scene.add(root);
  await buildDisplay(root);
  timings.steps.display = performance.now() - t0;

  gizmo = new TransformControls(camera, renderer.domElement);
  gizmo.setSize(0.9);
  scene.add(gizmo.getHelper());
  gizmo.addEventListener("dragging-changed", (e) => { orbit.enabled = !e.value; });
  gizmo.addEventListener("change", render);
  gizmo.addEventListener("objectChange", () => { requestUpdate("pose"); });
  makeHandles();

  await poolReady;
  await loadWeights();
  timings.steps.weights = performance.now() - t0;
  temperature = meta.defaults.temperature;
  mode = meta.defaults.mode;
  for (const m of meta.modes) { const o = document.createElement("option"); o.value = m; o.textContent = m; $("mode").appendChild(o); }
  $("mode").value = mode;
  setTemperatureUI(temperature);
  progress("warming up onnxruntime-web", 0.85);
  await pool.all("prepare", () => [{ temperature, mode }]);
  weightsAt = temperature; preparedMode = mode;
  const rest = Float32Array.from(meta.control_points.positions.flat());
  const warmed = await pool.all("warm", () => [{ targets: rest, mode, runs: WARM_RUNS, ms: WARM_MS }]);
  timings.steps.warm = Math.max(...warmed.map((r) => r.ms));
  progress("posing", 0.95);
  if (meta.pose) {
    const p = meta.poses.find((q) => q.name === meta.pose);
    setTargets(p.targets);
    $("pose-name").value = p.name;
  }
  if (meta.poses?.length > 1 && !meta.pose) {
    picked = meta.poses;
    const sel = $("pick-name");
    picked.forEach((p, i) => { const o = document.createElement("option"); o.value = String(i); o.textContent = p.name; sel.appendChild(o); });
    $("picker").classList.add("open");
    $("note").textContent = `${meta.poses_file} holds ${picked.length} deformations: pick one`;
  }
  await requestUpdate("initial");
  timings.pose.length = 0;
  wire();
  if (displayNote) $("note").textContent = displayNote;
  timings.ready = performance.now();
  timings.steps.total = timings.ready - t0;
  document.body.classList.add("ready");
  render();
  readyResolve(timings.ready);
}

function wire() {
  const view = $("view");
  let down = null;
  renderer.domElement.addEventListener("pointerdown", (e) => { down = [e.clientX, e.clientY, gizmo.axis]; });
  renderer.domElement.addEventListener("pointerup", (e) => {
    if (!down || down[2] || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > 4) { down = null; return; }
    down = null;
    const rect = renderer.domElement.getBoundingClientRect();
    const ray = new THREE.Raycaster();
    ray.setFromCamera(new THREE.Vector2(((e.clientX - rect.left) / rect.width) * 2 - 1,
                                        -((e.clientY - rect.top) / rect.height) * 2 + 1), camera);
    const hit = ray.intersectObjects(handles, false)[0];
    if (hit) select(hit.object.userData.index);
  });
  $("cp").addEventListener("change", () => select(Number($("cp").value)));
  $("heat").addEventListener("change", async () => {
    heatOn = $("heat").checked;
    try {
      if (heatOn) { if (selected < 0) select(0); await paintHeat(); } else clearHeat();
      render();
    } catch (err) { fail(err); }
  });
  $("temperature").addEventListener("input", () => {
    const t0 = performance.now();
    temperature = Math.fround(10 ** Number($("temperature").value));
    $("t-value").textContent = temperature.toPrecision(3);
    requestUpdate("temperature", t0);
  });
  $("mode").addEventListener("change", () => { mode = $("mode").value; requestUpdate("mode"); });
  $("reset").addEventListener("click", () => { setTargets(meta.control_points.positions); $("note").textContent = ""; requestUpdate("pose"); });
  $("save").addEventListener("click", savePose);
  $("load").addEventListener("click", () => $("load-file").click());
  $("load-file").addEventListener("change", async () => {
    const file = $("load-file").files[0];
    $("load-file").value = "";
    if (!file) return;
    try { await loadPoseText(await file.text(), file.name); } catch (err) {
      $("note").textContent = err.message; console.warn("neuralmls view: " + err.message);
    }
  });
  $("pick-apply").addEventListener("click", () => {
    const p = picked[Number($("pick-name").value)];
    $("picker").classList.remove("open");
    applyPose(p.name, p.targets, $("picker").dataset.file || meta.poses_file);
  });
  window.addEventListener("resize", () => {
    renderer.setSize(view.clientWidth, view.clientHeight);
    labels.setSize(view.clientWidth, view.clientHeight);
    camera.aspect = view.clientWidth / view.clientHeight;
    camera.updateProjectionMatrix();
    render();
  });
}

// ------------------------------------------------------------------ page API
Object.assign(api, {
  positions: () => Array.from(deformed),           // asset order, as `neuralmls deform` writes
  shownPositions: () => displays.map((d) => Array.from(d.position.array)),
  shownMaps: () => displays.map((d) => Array.from(d.map)),
  shownNormals: () => displays.map((d) => (d.normal ? Array.from(d.normal.array) : [])),
  state: () => ({ temperature, mode, selected: selected >= 0 ? meta.control_points.names[selected] : null,
                  targets: Array.from(targetArray()), workers: pool ? pool.count : 0, threads: 1,
                  precomputed: !!meta.logits, display: displayNote || meta.asset.display.kind,
                  points: n }),
  // screen position (CSS pixels in the page) of a control point, or of a point along one
  // of the gizmo's translate arrows (axis "X", "Y" or "Z") of the selected control point
  screen: (name, axis = null, along = 0.45) => {
    const h = handles[meta.control_points.names.indexOf(name)];
    const p = h.getWorldPosition(new THREE.Vector3());
    if (axis) {
      const factor = p.distanceTo(camera.position) * Math.min(1.9 * Math.tan(Math.PI * camera.fov / 360) / camera.zoom, 7);
      const dir = { X: [1, 0, 0], Y: [0, 1, 0], Z: [0, 0, 1] }[axis];
      p.add(new THREE.Vector3(...dir).multiplyScalar(along * factor * gizmo.size / 4));
    }
    p.project(camera);
    const rect = renderer.domElement.getBoundingClientRect();
    return [rect.left + (p.x + 1) / 2 * rect.width, rect.top + (1 - p.y) / 2 * rect.height];
  },
  gizmoAxis: () => gizmo.axis,
  // the rig's weights of one control point at the page's temperature (what the heat map shows)
  weightsOf: async (name) => {
    const cp = meta.control_points.names.indexOf(name), w = await selectedWeights();
    return Array.from({ length: n }, (_, p) => w[k * p + cp]);
  },
  shownColors: () => displays.map((d) => Array.from(d.object.geometry.getAttribute("color")?.array ?? [])),
  dragging: () => gizmo.dragging,
  // bench: a pose or temperature change through the page's own update path, resolved
  // once drawn (the figures land in timings.pose / timings.temperature)
  moveHandle: (name, xyz) => {
    const t0 = performance.now();
    handles[meta.control_points.names.indexOf(name)].position.set(...xyz);
    return requestUpdate("pose", t0);
  },
  setTemperature: (t) => {
    const t0 = performance.now();
    temperature = Math.fround(t);
    setTemperatureUI(temperature);
    return requestUpdate("temperature", t0);
  },
  idle: () => (running ? running.then(() => api.idle()) : Promise.resolve()),
});

window.addEventListener("unhandledrejection", (e) => fail(e.reason));
start().catch(fail);
