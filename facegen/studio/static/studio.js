// facegen studio: pick a vertex, drag it, see the edit. The server computes every edit
// (facegen/studio/api.py); this page shows meshes and sends handles. Mesh data is binary:
// the triangles once (the face's, and the heat-map inset's coarser ones on the same vertices), then
// a frame (JSON state + Float32 positions + Float32 heat) per change.
// Drawing is the costly part where the browser has no GPU (Chromium's SwiftShader: every pixel on
// the CPU): the face is lit per vertex (litMaterial), multisampling is on only with a GPU, and the
// markers and the drag line are SVG over the canvas, so picking and dragging do not redraw the face.
import * as THREE from 'three';
import { OrbitControls } from './vendor/three/OrbitControls.js';

const $ = (id) => document.getElementById(id);
const SKIN = [0.80, 0.64, 0.55];
const SVG_NS = 'http://www.w3.org/2000/svg';
const PART_COLOURS = ['#e6194b', '#3cb44b', '#ffe119', '#4363d8', '#f58231', '#911eb4', '#46f0f0', '#f032e6',
  '#bcf60c', '#fabebe', '#008080', '#e6beff'];
// The heat map's ramp (as facegen.render's heat maps): grey at 0, yellow, red, wine at the edit's largest move.
const HEAT = [[0, [0.72, 0.72, 0.72]], [0.33, [1.0, 0.86, 0.25]], [0.66, [0.88, 0.16, 0.1]], [1, [0.42, 0.0, 0.14]]];
const DRAG_PIXELS = 4; // a press that moves less is a click (pick only)
// "solving…" shows for a request that takes longer than this: a drag's edit usually arrives sooner,
// and drawing the label and then taking it away would take CPU from the solver meanwhile.
const BUSY_LABEL_MS = 250;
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
  if (m.textContent === text && m.className === kind) return; // no repaint for nothing
  m.textContent = text;
  m.className = kind;
}

// --- the scene -------------------------------------------------------------------------------

// The WebGL renderer's name, and whether it draws on the CPU (SwiftShader, llvmpipe, ...): there
// 4x multisampling more than doubles the time to draw a frame (70 -> 140 ms for the face and inset
// with MeshStandardMaterial at 770 x 760 px), so it is on only with a GPU, where it costs little.
function glRenderer() {
  const gl = document.createElement('canvas').getContext('webgl2');
  if (!gl) return { name: 'none', software: false };
  const info = gl.getExtension('WEBGL_debug_renderer_info');
  const name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
  gl.getExtension('WEBGL_lose_context')?.loseContext();
  return { name, software: /swiftshader|llvmpipe|softpipe|software|basic render/i.test(name) };
}

// Diffuse lighting (three's Lambert: hemisphere and directional lights, irradiance x colour / pi)
// evaluated per vertex, not per pixel: the fragment shader only writes the interpolated colour.
// The head's vertices are a few pixels apart on screen, so it looks as MeshStandardMaterial did
// (roughness 0.75: little specular), and SwiftShader draws it in about a third of the time.
function litMaterial() {
  return new THREE.ShaderMaterial({
    lights: true,
    vertexColors: true,
    uniforms: THREE.UniformsUtils.clone(THREE.UniformsLib.lights),
    vertexShader: `
      #include <common>
      #include <lights_pars_begin>
      #include <colorspace_pars_fragment>
      varying vec3 vShade;
      void main() {
        vec3 n = normalize(normalMatrix * normal);
        vec3 irradiance = getAmbientLightIrradiance(ambientLightColor);
        #if NUM_HEMI_LIGHTS > 0
        #pragma unroll_loop_start
        for ( int i = 0; i < NUM_HEMI_LIGHTS; i ++ ) {
          irradiance += getHemisphereLightIrradiance(hemisphereLights[ i ], n);
        }
        #pragma unroll_loop_end
        #endif
        #if NUM_DIR_LIGHTS > 0
        #pragma unroll_loop_start
        for ( int i = 0; i < NUM_DIR_LIGHTS; i ++ ) {
          irradiance += saturate(dot(n, directionalLights[ i ].direction)) * directionalLights[ i ].color;
        }
        #pragma unroll_loop_end
        #endif
        // sRGB output (the renderer's default) per vertex: the fragment shader does no pow() per pixel.
        vShade = sRGBTransferOETF(vec4(RECIPROCAL_PI * color * irradiance, 1.0)).rgb;
        gl_Position = projectionMatrix * modelViewMatrix * vec4(position, 1.0);
      }`,
    fragmentShader: `
      varying vec3 vShade;
      void main() { gl_FragColor = vec4(vShade, 1.0); }`,
  });
}

function buildScene(tris, heatTris) {
  const gpu = glRenderer();
  renderer = new THREE.WebGLRenderer({ canvas: $('canvas'), antialias: !gpu.software, preserveDrawingBuffer: true });
  studio.gl = { renderer: gpu.name, software: gpu.software, antialias: !gpu.software };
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
  // The heat map shares positions and normals; it has its own colours, and coarser triangles on a
  // subset of the vertices (api.heat_map_tris: the small inset draws as fast as that).
  const heatGeom = new THREE.BufferGeometry();
  heatGeom.setAttribute('position', posAttr);
  heatGeom.setAttribute('normal', normalAttr);
  heatGeom.setAttribute('color', heatAttr);
  heatGeom.setIndex(new THREE.BufferAttribute(heatTris, 1));
  mesh = new THREE.Mesh(geom, litMaterial());
  heatMesh = new THREE.Mesh(heatGeom, litMaterial());
  scene.add(mesh);
  heatScene.add(heatMesh);

  marker = dot('#1565c0', 1.3);
  mirrorMarker = dot('#64b5f6', 1.1);
  targetMarker = dot('#d81b60', 1.3);
  dragLine = { visible: false, a: new THREE.Vector3(), b: new THREE.Vector3(),
    el: svgChild('line', { stroke: '#d81b60' }) };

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

// --- the markers: SVG over the canvas ----------------------------------------------------------
// A marker is a sphere of `mm` radius at `position`, drawn always in front (as a disc of its
// projected size); moving one redraws only the SVG, not the face.

function svgChild(tag, attrs) {
  const el = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
  el.style.display = 'none';
  $('marks').appendChild(el);
  return el;
}

function dot(colour, mm) {
  return { visible: false, position: new THREE.Vector3(), mm,
    el: svgChild('circle', { fill: colour, 'fill-opacity': 0.9 }) };
}

const _p = new THREE.Vector3();
function toScreen(v) { // canvas CSS pixels from the top left
  _p.copy(v).project(camera);
  const c = $('canvas');
  return [(_p.x + 1) / 2 * c.clientWidth, (1 - _p.y) / 2 * c.clientHeight];
}

function drawMarks() {
  camera.updateMatrixWorld();
  const h = $('canvas').clientHeight, focal = h / 2 / Math.tan(THREE.MathUtils.degToRad(camera.fov / 2));
  for (const m of [marker, mirrorMarker, targetMarker]) {
    m.el.style.display = m.visible ? '' : 'none';
    if (!m.visible) continue;
    const [x, y] = toScreen(m.position);
    const depth = -_p.copy(m.position).applyMatrix4(camera.matrixWorldInverse).z;
    m.el.setAttribute('cx', x.toFixed(1));
    m.el.setAttribute('cy', y.toFixed(1));
    m.el.setAttribute('r', Math.max(1, m.mm * focal / Math.max(depth, 1e-6)).toFixed(1));
  }
  dragLine.el.style.display = dragLine.visible ? '' : 'none';
  if (dragLine.visible) {
    const [x1, y1] = toScreen(dragLine.a), [x2, y2] = toScreen(dragLine.b);
    Object.entries({ x1, y1, x2, y2 }).forEach(([k, v]) => dragLine.el.setAttribute(k, v.toFixed(1)));
  }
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

let renderQueued = 0; // the requestAnimationFrame id of a queued render (0: none)
function requestRender() {
  if (!renderQueued) renderQueued = requestAnimationFrame(() => { renderQueued = 0; render(); });
}

// Draw now instead of at the next animation frame (a new mesh arrived): the draw is then under way
// when the compositor takes the next frame, not started in it.
function renderNow() {
  if (renderQueued) { cancelAnimationFrame(renderQueued); renderQueued = 0; }
  render();
}

function render() {
  const w = $('canvas').clientWidth, h = $('canvas').clientHeight;
  renderer.setViewport(0, 0, w, h);
  renderer.setScissor(0, 0, w, h);
  renderer.render(scene, camera);
  drawMarks(); // the camera may have moved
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
  if (i === null) { mirrorMarker.visible = false; drawMarks(); return; }
  vertexPos(i, marker.position);
  const m = template.mirror ? template.mirror[i] : i;
  mirrorMarker.visible = $('symmetric').checked && m !== i;
  if (mirrorMarker.visible) vertexPos(m, mirrorMarker.position);
  drawMarks();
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
  dragLine.a.copy(drag.start);
  dragLine.b.copy(p);
  dragLine.visible = true;
  ['dx', 'dy', 'dz'].forEach((id, k) => { $(id).value = drag.d[k].toFixed(2); });
  drawMarks();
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

function hideDragMarks() { targetMarker.visible = false; dragLine.visible = false; drawMarks(); }

function onPointerUp(ev) {
  if (!drag) return;
  const d = drag;
  drag = null;
  controls.enabled = true;
  // After a drag the target and its line stay on screen while the edit is solved, until the
  // edited face is drawn.
  if (d.moved && !studio.busy) { sendEdit(d.vertex, d.d); return; }
  hideDragMarks();
}

// --- edits and the other requests ---------------------------------------------------------------

// The latest frame's times: read (performance.now when its bytes were in), apply_ms (reading it,
// normals, heat colours, the panel), render_ms (issuing the draw calls) and server_ms (the server's
// time answering, from its Server-Timing header).
const lastFrame = {};

async function frameRequest(path, body) {
  if (studio.busy) return;
  studio.busy = true;
  const label = setTimeout(() => { $('busy').hidden = false; }, BUSY_LABEL_MS);
  try {
    const r = await api(path, body);
    const buf = await r.arrayBuffer();
    lastFrame.read = performance.now();
    const dur = /dur=([0-9.]+)/.exec(r.headers.get('Server-Timing') || '');
    lastFrame.server_ms = dur ? Number(dur[1]) : null;
    targetMarker.visible = dragLine.visible = false; // a drag's marks go with the face they were on
    applyFrame(buf);
    const t = performance.now();
    renderNow();
    lastFrame.apply_ms = t - lastFrame.read;
    lastFrame.render_ms = performance.now() - t;
    return true;
  } catch (e) {
    hideDragMarks();
    say(e.message, 'error');
    return false;
  } finally {
    studio.busy = false;
    clearTimeout(label);
    $('busy').hidden = true;
  }
}

// The time from a release (or Apply) to the edited face on screen, kept in studio.latencies (ms
// from t0; benchmarks/studio_latency.py reads them): response (the frame's bytes read), server and
// solver (the server's time answering and its solver's), apply and render (in the page: reading
// the frame, normals, heat colours, the panel; issuing the draw calls), drawn (the GPU has drawn
// the face), first_frame (the next animation frame begins: the one that takes the canvas to the
// compositor) and total: the animation frame after that one begins, when the face is on screen.
// "Drawn" is a 1-pixel readPixels, which returns once the GPU has executed the draw calls: with
// software GL (SwiftShader) that takes 20-40 ms, during which Chromium goes on beginning animation
// frames, so a frame callback alone (what this page measured before) can come before the face is
// drawn; a WebGL fence, the non-blocking way, reports some 20 ms after readPixels returns.
const PIXEL = new Uint8Array(4);

async function sendEdit(vertex, d) {
  if (studio.busy) { hideDragMarks(); return; }
  say('');
  const t0 = performance.now();
  const ok = await frameRequest('/api/edit', { vertex, displacement: d, symmetric: $('symmetric').checked });
  if (!ok) return;
  const gl = renderer.getContext();
  gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, PIXEL); // waits for the GPU (see above)
  const drawn = performance.now();
  const f = { ...lastFrame };
  const last = studio.state.edits[studio.state.edits.length - 1];
  requestAnimationFrame(() => {
    const t1 = performance.now();
    requestAnimationFrame(() => {
      const t2 = performance.now();
      studio.latencies.push({ total_ms: t2 - t0, response_ms: f.read - t0, solver_ms: last.seconds * 1000,
        server_ms: f.server_ms, apply_ms: f.apply_ms, render_ms: f.render_ms, drawn_ms: drawn - t0,
        first_frame_ms: t1 - t0 });
      $('m-latency').textContent = `${Math.round(t2 - t0)} ms`;
    });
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
    const [tris, heatTris] = await Promise.all(['/api/topology', '/api/heat-topology'].map(
      async (path) => new Uint32Array(await (await api(path)).arrayBuffer())));
    buildScene(tris, heatTris);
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
