// facegen studio: pick a vertex, drag it, see the edit. The server computes every edit
// (facegen/studio/api.py); this page shows meshes and sends handles. Mesh data is binary:
// the triangles once, then a frame (JSON state + Float32 positions + Float32 heat) per change.
import * as THREE from 'three';
import { OrbitControls } from './vendor/three/OrbitControls.js';

const $ = (id) => document.getElementById(id);
const SKIN = [0.80, 0.64, 0.55];
const PART_COLOURS = ['#e6194b', '#3cb44b', '#ffe119', '#4363d8', '#f58231', '#911eb4', '#46f0f0', '#f032e6',
  '#bcf60c', '#fabebe', '#008080', '#e6beff'];
// The heat map's ramp (as facegen.render's heat maps): grey at 0, yellow, red, wine at the edit's largest move.
const HEAT = [[0, [0.72, 0.72, 0.72]], [0.33, [1.0, 0.86, 0.25]], [0.66, [0.88, 0.16, 0.1]], [1, [0.42, 0.0, 0.14]]];
const DRAG_PIXELS = 4; // a press that moves less is a click (pick only)
const NEAR_LANDMARK_MM = 4;

const studio = { ready: false, latencies: [], state: null, selected: null, busy: false };
window.studio = studio; // the tests and benchmarks/studio_latency.py read this

let template, V, posAttr, normalAttr, colourAttr, heatAttr, mesh, heatMesh;
let renderer, scene, heatScene, camera, controls, marker, targetMarker, mirrorMarker, dragLine;
const landmarkOf = new Map();

async function api(path, body) {
  const init = body === undefined ? {} : {
    method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify(body) };
  const r = await fetch(path, init);
  if (!r.ok) {
    let msg = `${r.status} ${r.statusText}`;
    try { msg = (await r.json()).error || msg; } catch (e) { /* not JSON: keep the status line */ }
    throw new Error(msg);
  }
  return r;
}

function say(text, kind = '') {
  const m = $('message');
  m.textContent = text;
  m.className = kind;
}

// --- the scene -------------------------------------------------------------------------------

function buildScene(tris) {
  renderer = new THREE.WebGLRenderer({ canvas: $('canvas'), antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio);
  renderer.setScissorTest(true);
  scene = new THREE.Scene();
  heatScene = new THREE.Scene();
  for (const s of [scene, heatScene]) {
    s.background = new THREE.Color(s === scene ? 0xf4f4f2 : 0xffffff);
    s.add(new THREE.HemisphereLight(0xffffff, 0x888880, 1.6));
  }
  camera = new THREE.PerspectiveCamera(28, 1, 1, 10000);
  const light = new THREE.DirectionalLight(0xffffff, 1.6);
  light.position.set(0.3, 0.4, 1);
  camera.add(light);
  scene.add(camera);
  const heatLight = new THREE.DirectionalLight(0xffffff, 1.2);
  heatLight.position.set(0.3, 0.4, 1);
  heatScene.add(heatLight);

  const geom = new THREE.BufferGeometry();
  posAttr = new THREE.BufferAttribute(new Float32Array(V * 3), 3).setUsage(THREE.DynamicDrawUsage);
  normalAttr = new THREE.BufferAttribute(new Float32Array(V * 3), 3).setUsage(THREE.DynamicDrawUsage);
  colourAttr = new THREE.BufferAttribute(new Float32Array(V * 3), 3);
  heatAttr = new THREE.BufferAttribute(new Float32Array(V * 3), 3).setUsage(THREE.DynamicDrawUsage);
  const index = new THREE.BufferAttribute(tris, 1);
  geom.setAttribute('position', posAttr);
  geom.setAttribute('normal', normalAttr);
  geom.setAttribute('color', colourAttr);
  geom.setIndex(index);
  // The heat map shares positions, normals and triangles; only its colours differ.
  const heatGeom = new THREE.BufferGeometry();
  heatGeom.setAttribute('position', posAttr);
  heatGeom.setAttribute('normal', normalAttr);
  heatGeom.setAttribute('color', heatAttr);
  heatGeom.setIndex(index);
  const material = new THREE.MeshStandardMaterial({ vertexColors: true, roughness: 0.75, metalness: 0 });
  mesh = new THREE.Mesh(geom, material);
  heatMesh = new THREE.Mesh(heatGeom, material);
  scene.add(mesh);
  heatScene.add(heatMesh);

  const dot = (colour, r) => new THREE.Mesh(new THREE.SphereGeometry(r, 16, 12),
    new THREE.MeshBasicMaterial({ color: colour, depthTest: false, transparent: true, opacity: 0.9 }));
  marker = dot(0x1565c0, 1.3);
  mirrorMarker = dot(0x64b5f6, 1.1);
  targetMarker = dot(0xd81b60, 1.3);
  dragLine = new THREE.Line(new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(), new THREE.Vector3()]),
    new THREE.LineBasicMaterial({ color: 0xd81b60, depthTest: false }));
  for (const o of [marker, mirrorMarker, targetMarker, dragLine]) { o.visible = false; o.renderOrder = 10; scene.add(o); }

  const canvas = $('canvas');
  // Registered before OrbitControls' own listener, so a press on the face can turn it off first.
  canvas.addEventListener('pointerdown', onPointerDown);
  canvas.addEventListener('pointermove', onPointerMove);
  canvas.addEventListener('pointerup', onPointerUp);
  canvas.addEventListener('pointerleave', () => { $('hover').style.display = 'none'; });
  controls = new OrbitControls(camera, canvas);
  controls.addEventListener('change', requestRender);
  new ResizeObserver(resize).observe($('view'));
}

function fitCamera() {
  mesh.geometry.computeBoundingSphere();
  const s = mesh.geometry.boundingSphere;
  const d = s.radius / Math.sin(THREE.MathUtils.degToRad(camera.fov / 2)) * 0.9;
  controls.target.copy(s.center);
  camera.position.set(s.center.x + d * 0.25, s.center.y + d * 0.05, s.center.z + d * 0.97);
  camera.near = d / 100;
  camera.far = d * 10;
  camera.updateProjectionMatrix();
  controls.update();
}

function resize() {
  const v = $('view');
  renderer.setSize(v.clientWidth, v.clientHeight, false);
  camera.aspect = v.clientWidth / Math.max(1, v.clientHeight);
  camera.updateProjectionMatrix();
  requestRender();
}

function insetRect() { // the heat map's viewport, CSS pixels from the bottom left
  const w = $('canvas').clientWidth, h = $('canvas').clientHeight;
  const iw = Math.round(Math.min(w, h) * 0.38);
  return { x: w - iw - 8, y: 24, w: iw, h: iw };
}

let renderQueued = false;
function requestRender() {
  if (renderQueued) return;
  renderQueued = true;
  requestAnimationFrame(() => { renderQueued = false; render(); });
}

function render() {
  const w = $('canvas').clientWidth, h = $('canvas').clientHeight;
  renderer.setViewport(0, 0, w, h);
  renderer.setScissor(0, 0, w, h);
  renderer.render(scene, camera);
  const showHeat = $('show-heat').checked;
  $('heat-label').style.display = showHeat ? '' : 'none';
  if (showHeat) {
    const r = insetRect();
    const aspect = camera.aspect;
    camera.aspect = 1;
    camera.updateProjectionMatrix();
    heatScene.children[1].position.copy(camera.position);
    renderer.setViewport(r.x, r.y, r.w, r.h);
    renderer.setScissor(r.x, r.y, r.w, r.h);
    renderer.render(heatScene, camera);
    camera.aspect = aspect;
    camera.updateProjectionMatrix();
  }
}

// --- colours ---------------------------------------------------------------------------------

function paintBase() {
  const parts = document.querySelector('input[name=colours]:checked').value === 'parts';
  const c = new THREE.Color();
  for (let i = 0; i < V; i++) {
    if (parts) c.set(PART_COLOURS[template.part_ids[i] % PART_COLOURS.length]);
    else c.setRGB(...SKIN);
    colourAttr.setXYZ(i, c.r, c.g, c.b);
  }
  colourAttr.needsUpdate = true;
  $('legend').innerHTML = parts ? template.parts.map((n, k) =>
    `<span><i style="background:${PART_COLOURS[k % PART_COLOURS.length]}"></i>${n}</span>`).join('') : '';
  requestRender();
}

function paintHeat(moved) {
  let top = 0;
  for (let i = 0; i < V; i++) top = Math.max(top, moved[i]);
  const a = heatAttr.array;
  for (let i = 0; i < V; i++) {
    const t = top > 0 ? moved[i] / top : 0;
    let k = 1;
    while (k < HEAT.length - 1 && t > HEAT[k][0]) k++;
    const [t0, c0] = HEAT[k - 1], [t1, c1] = HEAT[k];
    const f = Math.min(1, Math.max(0, (t - t0) / (t1 - t0)));
    for (let j = 0; j < 3; j++) a[3 * i + j] = c0[j] + f * (c1[j] - c0[j]);
  }
  heatAttr.needsUpdate = true;
  $('heat-label').textContent = top > 0 ? `heat map: mm moved by the last edit (0 – ${top.toFixed(2)} mm)`
    : 'heat map: no edit yet';
}

// --- frames: the server's state and mesh -------------------------------------------------------

function applyFrame(buf) {
  const n = new DataView(buf).getUint32(0, true);
  const state = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  const positions = new Float32Array(buf, 4 + n, V * 3);
  const moved = new Float32Array(buf, 4 + n + V * 12, V);
  posAttr.array.set(positions);
  posAttr.needsUpdate = true;
  mesh.geometry.computeVertexNormals(); // fills the shared normal attribute
  mesh.geometry.computeBoundingSphere();
  mesh.geometry.computeBoundingBox();
  heatMesh.geometry.boundingSphere = mesh.geometry.boundingSphere;
  paintHeat(moved);
  studio.state = state;
  showState(state);
  placeMarkers();
  requestRender();
}

function fmt(x, digits = 2) { return x === null || x === undefined ? '–' : Number(x).toFixed(digits); }

function handleText(h) {
  const v = h.displacement ? `[${h.displacement.map((c) => fmt(c, 2)).join(', ')}]`
    : `to [${h.target.map((c) => fmt(c, 1)).join(', ')}]`;
  return `${h.vertex} ${v}${h.symmetric ? ' ↔' : ''}`;
}

function showState(s) {
  $('face').textContent = `${s.face} — ${s.base}${s.recipe ? ` — ${s.recipe}` : ''}`;
  const last = s.edits[s.edits.length - 1];
  $('m-in').textContent = last ? fmt(last.delta_in) : '–';
  $('m-out').textContent = last ? fmt(last.delta_out, 3) : '–';
  $('m-res').textContent = last ? fmt(last.residual) : '–';
  $('m-max').textContent = last ? fmt(last.max_moved) : '–';
  $('m-solver').textContent = last ? `${Math.round(last.seconds * 1000)} ms` : '–';
  const list = $('edits');
  list.innerHTML = '';
  for (const e of s.edits) {
    const li = document.createElement('li');
    li.textContent = `${e.name}: ${e.handles.map(handleText).join('; ')} — in ${fmt(e.delta_in)}, out ${fmt(e.delta_out, 3)}, residual ${fmt(e.residual)} mm`;
    list.appendChild(li);
  }
  for (const name of s.redo_names) {
    const li = document.createElement('li');
    li.className = 'undone';
    li.textContent = `${name} (undone)`;
    list.appendChild(li);
  }
  $('undo').disabled = s.undo === 0;
  $('redo').disabled = s.redo === 0;
  if (!$('save-path').value) $('save-path').value = s.recipe || 'studio.yaml';
}

// --- picking and dragging -----------------------------------------------------------------------

const raycaster = new THREE.Raycaster();
function ndc(ev) {
  const r = $('canvas').getBoundingClientRect();
  return new THREE.Vector2(((ev.clientX - r.left) / r.width) * 2 - 1, -((ev.clientY - r.top) / r.height) * 2 + 1);
}

function inInset(ev) {
  if (!$('show-heat').checked) return false;
  const c = $('canvas').getBoundingClientRect(), r = insetRect();
  const x = ev.clientX - c.left, y = c.height - (ev.clientY - c.top);
  return x >= r.x && x <= r.x + r.w && y >= r.y && y <= r.y + r.h;
}

function vertexPos(i, out = new THREE.Vector3()) { return out.fromBufferAttribute(posAttr, i); }

function pick(ev) { // the hit triangle's corner nearest the hit point
  if (inInset(ev)) return null;
  camera.updateMatrixWorld(); // the controls move the camera; its matrices update only when drawn
  raycaster.setFromCamera(ndc(ev), camera);
  const hit = raycaster.intersectObject(mesh, false)[0];
  if (!hit) return null;
  let best = -1, bestD = Infinity;
  for (const i of [hit.face.a, hit.face.b, hit.face.c]) {
    const d = vertexPos(i).distanceTo(hit.point);
    if (d < bestD) { bestD = d; best = i; }
  }
  return best;
}

function nearestLandmark(i) {
  const p = vertexPos(i), q = new THREE.Vector3();
  let best = null, bestD = Infinity;
  for (const [name, v] of Object.entries(template.landmarks)) {
    const d = vertexPos(v, q).distanceTo(p);
    if (d < bestD) { bestD = d; best = name; }
  }
  return best === null ? null : { name: best, vertex: template.landmarks[best], mm: bestD };
}

function select(i) {
  studio.selected = i;
  const own = landmarkOf.get(i);
  $('picked').textContent = `vertex ${i}${own ? ` — landmark ${own}` : ''} (${template.parts[template.part_ids[i]]})`;
  $('picked').className = '';
  const near = own ? null : nearestLandmark(i);
  const box = $('near');
  box.innerHTML = '';
  if (near && near.mm <= NEAR_LANDMARK_MM) {
    box.append(`near landmark ${near.name} (${near.mm.toFixed(1)} mm) `);
    const b = document.createElement('button');
    b.textContent = 'use it';
    b.onclick = () => select(near.vertex);
    box.append(b);
  }
  const sym = $('symmetric');
  const midplane = template.mirror && template.mirror[i] === i;
  sym.disabled = !template.mirror || midplane;
  if (sym.disabled) sym.checked = false;
  sym.parentElement.title = midplane ? 'this vertex is its own mirror (on the mid-plane)' : '';
  $('apply').disabled = false;
  placeMarkers();
}

function placeMarkers() {
  const i = studio.selected;
  marker.visible = i !== null;
  if (i === null) { mirrorMarker.visible = false; requestRender(); return; }
  vertexPos(i, marker.position);
  const m = template.mirror ? template.mirror[i] : i;
  mirrorMarker.visible = $('symmetric').checked && m !== i;
  if (mirrorMarker.visible) vertexPos(m, mirrorMarker.position);
  requestRender();
}

let drag = null;
function onPointerDown(ev) {
  if (ev.button !== 0 || ev.altKey || studio.busy) return; // OrbitControls turns the view
  const i = pick(ev);
  if (i === null) return;
  controls.enabled = false;
  select(i);
  const start = vertexPos(i);
  const normal = camera.getWorldDirection(new THREE.Vector3()).negate();
  drag = { vertex: i, start, plane: new THREE.Plane().setFromNormalAndCoplanarPoint(normal, start),
    x0: ev.clientX, y0: ev.clientY, moved: false, d: [0, 0, 0] };
  $('canvas').setPointerCapture(ev.pointerId);
}

let hoverQueued = null;
function onPointerMove(ev) {
  if (!drag) { // hover: name the landmark under the cursor, once per frame at most
    if (hoverQueued === null && !studio.busy) {
      hoverQueued = requestAnimationFrame(() => { hoverQueued = null; hover(ev); });
    }
    return;
  }
  if (Math.hypot(ev.clientX - drag.x0, ev.clientY - drag.y0) >= DRAG_PIXELS) drag.moved = true;
  if (!drag.moved) return;
  raycaster.setFromCamera(ndc(ev), camera);
  const p = raycaster.ray.intersectPlane(drag.plane, new THREE.Vector3());
  if (!p) return;
  drag.d = [p.x - drag.start.x, p.y - drag.start.y, p.z - drag.start.z];
  targetMarker.position.copy(p);
  targetMarker.visible = true;
  dragLine.geometry.setFromPoints([drag.start, p]);
  dragLine.visible = true;
  ['dx', 'dy', 'dz'].forEach((id, k) => { $(id).value = drag.d[k].toFixed(2); });
  requestRender();
}

function hover(ev) {
  const box = $('hover');
  const i = pick(ev);
  const near = i === null ? null : nearestLandmark(i);
  if (!near || near.mm > NEAR_LANDMARK_MM) { box.style.display = 'none'; return; }
  const r = $('view').getBoundingClientRect();
  box.textContent = near.mm < 0.01 ? near.name : `${near.name} (${near.mm.toFixed(1)} mm)`;
  box.style.left = `${ev.clientX - r.left + 14}px`;
  box.style.top = `${ev.clientY - r.top + 10}px`;
  box.style.display = 'block';
}

function onPointerUp(ev) {
  if (!drag) return;
  const d = drag;
  drag = null;
  controls.enabled = true;
  targetMarker.visible = false;
  dragLine.visible = false;
  requestRender();
  if (d.moved) sendEdit(d.vertex, d.d);
}

// --- edits and the other requests ---------------------------------------------------------------

async function frameRequest(path, body) {
  if (studio.busy) return;
  studio.busy = true;
  $('busy').hidden = false;
  try {
    const r = await api(path, body);
    applyFrame(await r.arrayBuffer());
    return true;
  } catch (e) {
    say(e.message, 'error');
    return false;
  } finally {
    studio.busy = false;
    $('busy').hidden = true;
  }
}

async function sendEdit(vertex, d) {
  if (studio.busy) return;
  say('');
  const t0 = performance.now();
  const ok = await frameRequest('/api/edit', { vertex, displacement: d, symmetric: $('symmetric').checked });
  if (!ok) return;
  const tFrame = performance.now();
  // The frame was uploaded and a render queued; this callback runs right after that render.
  requestAnimationFrame(() => {
    const t1 = performance.now();
    const last = studio.state.edits[studio.state.edits.length - 1];
    studio.latencies.push({ total_ms: t1 - t0, response_ms: tFrame - t0, solver_ms: last.seconds * 1000 });
    $('m-latency').textContent = `${Math.round(t1 - t0)} ms`;
  });
}

async function save() {
  const path = $('save-path').value.trim();
  if (!path) { say('give a file name to save to', 'error'); return; }
  try {
    const r = await (await api('/api/save', { path })).json();
    say(`saved ${r.saved} — run: facegen edit ${r.saved}`, 'ok');
    studio.saved = r.saved;
  } catch (e) {
    say(`not saved: ${e.message} (your edits are kept; choose another path)`, 'error');
  }
}

async function preview() {
  const pre = $('recipe-text');
  if (!pre.hidden) { pre.hidden = true; return; }
  try {
    const r = await (await api('/api/preview', { path: $('save-path').value.trim() || 'studio.yaml' })).json();
    pre.textContent = r.text;
    pre.hidden = false;
  } catch (e) { say(e.message, 'error'); }
}

async function openRecipe() {
  const recipe = $('open-path').value.trim();
  if (!recipe) { say('give the recipe to open', 'error'); return; }
  const face = $('open-face').value.trim();
  if (await frameRequest('/api/open', face ? { recipe, face } : { recipe })) {
    $('save-path').value = studio.state.recipe || $('save-path').value;
    say(`opened ${studio.state.face}: ${studio.state.edits.length} edits replayed`, 'ok');
  }
}

async function newFace() {
  const seed = Number($('new-seed').value), index = Number($('new-index').value);
  if (await frameRequest('/api/open', { base: { seed, index } })) say(`new face ${studio.state.face}`, 'ok');
}

function typedDisplacement() {
  if (studio.selected === null) return;
  const d = ['dx', 'dy', 'dz'].map((id) => Number($(id).value));
  if (d.some((c) => !Number.isFinite(c))) { say('type three numbers (mm)', 'error'); return; }
  sendEdit(studio.selected, d);
}

function onKey(ev) {
  if (ev.target.tagName === 'INPUT') return;
  const key = ev.key.toLowerCase();
  if ((ev.ctrlKey || ev.metaKey) && key === 'z') {
    ev.preventDefault();
    frameRequest(ev.shiftKey ? '/api/redo' : '/api/undo', {});
  } else if ((ev.ctrlKey || ev.metaKey) && key === 'y') {
    ev.preventDefault();
    frameRequest('/api/redo', {});
  }
}

async function main() {
  try {
    template = await (await api('/api/template')).json();
    V = template.n_verts;
    for (const [name, v] of Object.entries(template.landmarks)) if (!landmarkOf.has(v)) landmarkOf.set(v, name);
    const tris = new Uint32Array(await (await api('/api/topology')).arrayBuffer());
    buildScene(tris);
    paintBase();
    applyFrame(await (await api('/api/frame')).arrayBuffer());
    resize();
    fitCamera();
  } catch (e) {
    say(`cannot start: ${e.message}`, 'error');
    return;
  }
  document.querySelectorAll('input[name=colours]').forEach((r) => r.addEventListener('change', paintBase));
  $('show-heat').addEventListener('change', requestRender);
  $('symmetric').addEventListener('change', placeMarkers);
  $('apply').onclick = typedDisplacement;
  $('undo').onclick = () => frameRequest('/api/undo', {});
  $('redo').onclick = () => frameRequest('/api/redo', {});
  $('save').onclick = save;
  $('open').onclick = openRecipe;
  $('new').onclick = newFace;
  $('preview').onclick = preview;
  window.addEventListener('keydown', onKey);
  // For tests and benchmarks: where vertex i is on screen (client pixels), and the mesh shown.
  studio.screenOf = (i) => {
    camera.updateMatrixWorld();
    const p = vertexPos(i).project(camera);
    const r = $('canvas').getBoundingClientRect();
    return { x: r.left + (p.x + 1) / 2 * r.width, y: r.top + (1 - p.y) / 2 * r.height };
  };
  studio.positions = () => Array.from(posAttr.array);
  render();
  requestAnimationFrame(() => { studio.ready = true; }); // ready once the face is on screen
}

main();
