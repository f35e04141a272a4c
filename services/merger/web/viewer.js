// The live map viewer: tiles from /maps/{map}/tileset.json (3D Tiles 1.1, the same tiles a
// CesiumJS client streams), chosen by screen-space error and replaced when their content
// hash changes; updates from /maps/{map}/events (server-sent events), ETag polling of the
// tileset when the event stream is down; trajectories and camera frusta from
// /maps/{map}/frames. What the scene holds is exposed on <body> as data attributes
// (data-scene-faces, data-scene-vertices, data-map-faces, data-map-version, ...), which
// the browser test reads.
import * as THREE from 'three';
import { GLTFLoader } from '/static/three/examples/jsm/loaders/GLTFLoader.js';
import { OrbitControls } from '/static/three/examples/jsm/controls/OrbitControls.js';
import { authed, showTokenBox } from '/static/auth.js';

// Bearer tokens: the page's #access_token=TOKEN or the one kept for this tab (auth.js).
const mapId = decodeURIComponent(location.pathname.split('/')[2] || '');
const base = `/maps/${encodeURIComponent(mapId)}`;
const params = new URLSearchParams(location.search);
// Largest screen-space error, pixels, before a tile is refined into its children
// (?lod=full: always the full-resolution leaves).
const maxSse = params.get('lod') === 'full' ? 0 : Number(params.get('sse') || 16);
let colorMode = ['rgb', 'elevation', 'semantic'].includes(params.get('color')) ? params.get('color') : 'rgb';
document.getElementById('title').textContent = mapId;
document.title = `${mapId} - terrainmesh`;

// The map's ENU frame (x east, y north, z up) drawn in three.js's y-up frame.
const enu = (e, n, u) => new THREE.Vector3(e, u, -n);

const container = document.getElementById('scene');
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
renderer.setSize(container.clientWidth, container.clientHeight);
container.append(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xdde6ee);
scene.add(new THREE.HemisphereLight(0xffffff, 0x667788, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.2);
sun.position.set(0.4, 1, 0.3);
scene.add(sun);
const camera = new THREE.PerspectiveCamera(50, container.clientWidth / container.clientHeight, 0.5, 200000);
camera.position.set(0, 300, 300);
const controls = new OrbitControls(camera, renderer.domElement);
controls.enableDamping = true;
const tilesGroup = new THREE.Group();
const tracksGroup = new THREE.Group();
scene.add(tilesGroup, tracksGroup);
const loader = new GLTFLoader();

const state = {
  tileset: null, tilesetEtag: null, tilesetBusy: false, tilesetDirty: true,
  tiles: new Map(),            // content uri -> { object, faces, vertices } or { loading: true }
  framed: false, summary: null, frames: [], nextFrame: 0, framesBusy: false,
  samples: [],                 // [time s, keyframes] for the throughput
  zRange: [0, 1],
};

function setData(name, value) { document.body.dataset[name] = String(value); }

// ---------- tiles ----------

function tileUriList(tile, out) {
  if (tile.content) out.push(tile.content.uri);
  for (const c of tile.children || []) tileUriList(c, out);
  return out;
}

function requestTile(uri) {
  if (state.tiles.has(uri)) return;
  state.tiles.set(uri, { loading: true });
  loader.load(authed(`${base}/${uri}`), (gltf) => {
    let faces = 0, vertices = 0;
    gltf.scene.traverse((o) => {
      if (o.isMesh) {
        const g = o.geometry;
        vertices += g.attributes.position.count;
        faces += (g.index ? g.index.count : g.attributes.position.count) / 3;
        // COLOR_0 holds the image's sRGB values; three.js shades in linear light.
        if (g.attributes.color) g.userData.rgb = srgbToLinear(g.attributes.color);
        o.material.side = THREE.DoubleSide;
        // glTF's default material is fully metallic, which renders black without an
        // environment map: terrain is a rough dielectric.
        o.material.metalness = 0.0;
        o.material.roughness = 1.0;
        applyColor(o);
      }
    });
    gltf.scene.visible = false;
    tilesGroup.add(gltf.scene);
    state.tiles.set(uri, { object: gltf.scene, faces, vertices });
    selectTiles();
  }, undefined, (err) => {
    console.warn('tile', uri, err);
    state.tiles.delete(uri);
  });
}

// The loaded object for a content uri: its own, or while that loads, the previous
// content of the same tile (same path, older hash), so updates never leave holes.
function loadedFor(uri) {
  const t = state.tiles.get(uri);
  if (t && t.object) return [uri, t];
  const path = uri.split('?')[0];
  for (const [u, x] of state.tiles) if (x.object && u.split('?')[0] === path) return [u, x];
  return null;
}

function isReady(tile) {
  if (!tile.content) return (tile.children || []).every(isReady);
  return loadedFor(tile.content.uri) !== null;
}

function requestNearest(tile) {
  if (tile.content) requestTile(tile.content.uri);
  else for (const c of tile.children || []) requestNearest(c);
}

const frustum = new THREE.Frustum();
function screenSpaceError(tile) {
  const b = tile.boundingVolume.box;
  const centre = enu(b[0], b[1], b[2]);
  const radius = Math.hypot(b[3], b[7], b[11]);
  const distance = Math.max(camera.position.distanceTo(centre) - radius, 1e-3);
  const fov = THREE.MathUtils.degToRad(camera.fov);
  return tile.geometricError * renderer.domElement.height / (2 * distance * Math.tan(fov / 2));
}

// REPLACE refinement: a tile is refined into its children when its error covers more than
// maxSse pixels and all of them are loaded; until then it stays.
function select(tile, shown) {
  const children = tile.children || [];
  if (children.length > 0 && (maxSse === 0 || screenSpaceError(tile) > maxSse)) {
    for (const c of children) requestNearest(c);
    if (children.every(isReady)) {
      for (const c of children) select(c, shown);
      return;
    }
  }
  if (tile.content) {
    requestTile(tile.content.uri);
    const loaded = loadedFor(tile.content.uri);
    if (loaded) shown.add(loaded[0]);
  } else {
    for (const c of children) select(c, shown);
  }
}

function selectTiles() {
  if (!state.tileset) return;
  camera.updateMatrixWorld();
  frustum.setFromProjectionMatrix(new THREE.Matrix4().multiplyMatrices(camera.projectionMatrix, camera.matrixWorldInverse));
  const shown = new Set();
  select(state.tileset.root, shown);
  let faces = 0, vertices = 0, nShown = 0, classed = 0;
  for (const [uri, t] of state.tiles) {
    if (!t.object) continue;
    const visible = shown.has(uri);
    t.object.visible = visible;
    if (visible) {
      faces += t.faces; vertices += t.vertices; nShown += 1;
      t.object.traverse((o) => { if (o.isMesh && o.geometry.userData.classed) classed += o.geometry.attributes.position.count; });
    }
  }
  // Vertices on screen drawn in their class colours (all of them in the semantic colouring
  // when every keyframe has class scores; tiles without classes keep the image colours).
  setData('sceneClassedVertices', classed);
  setData('sceneFaces', faces);
  setData('sceneVertices', vertices);
  setData('tilesShown', nShown);
  document.getElementById('tiles').textContent = `${nShown} / ${[...state.tiles.values()].filter((t) => t.object).length}`;
  const want = state.tileset ? tileUriList(state.tileset.root, []).length : 0;
  setData('tilesetTiles', want);
}

function dropStaleTiles() {
  const current = new Set(tileUriList(state.tileset.root, []));
  for (const [uri, t] of state.tiles) {
    if (current.has(uri)) continue;
    // Keep a stale tile until its replacement (same tile path, new hash) is loaded.
    const path = uri.split('?')[0];
    const replacement = [...current].find((u) => u.split('?')[0] === path);
    const replacementReady = replacement && state.tiles.get(replacement) && state.tiles.get(replacement).object;
    if (replacement && !replacementReady) continue;
    if (t.object) {
      tilesGroup.remove(t.object);
      t.object.traverse((o) => { if (o.isMesh) { o.geometry.dispose(); o.material.dispose(); } });
    }
    state.tiles.delete(uri);
  }
}

async function refreshTileset() {
  if (state.tilesetBusy) { state.tilesetDirty = true; return; }
  state.tilesetBusy = true;
  state.tilesetDirty = false;
  try {
    const headers = state.tilesetEtag ? { 'If-None-Match': state.tilesetEtag } : {};
    const r = await fetch(authed(`${base}/tileset.json`), { headers });
    if (r.status === 200) {
      state.tilesetEtag = r.headers.get('ETag');
      state.tileset = await r.json();
      setData('tilesetVersion', state.tilesetEtag || '');
      if (!state.framed) frameCamera();
      selectTiles();
    }
  } catch (e) {
    console.warn('tileset', e);
  } finally {
    state.tilesetBusy = false;
    if (state.tilesetDirty) setTimeout(refreshTileset, 500);
  }
}

// The map version of the tileset held (its ETag is "map-incarnation-version").
function tilesetVersion() {
  const m = /-(\d+)"?$/.exec(state.tilesetEtag || '');
  return m ? Number(m[1]) : -1;
}

function frameCamera() {
  const b = state.tileset.root.boundingVolume.box;
  const centre = enu(b[0], b[1], b[2]);
  const r = Math.max(Math.hypot(b[3], b[7], b[11]), 10);
  controls.target.copy(centre);
  camera.position.copy(centre.clone().add(new THREE.Vector3(0.35 * r, 1.3 * r, 1.1 * r)));
  camera.near = r / 1000; camera.far = r * 100; camera.updateProjectionMatrix();
  state.framed = true;
}

// ---------- colours ----------

const ramp = [[0.0, [48, 18, 59]], [0.25, [50, 136, 189]], [0.5, [102, 194, 165]], [0.75, [254, 224, 139]], [1.0, [158, 1, 66]]];
function rampColor(t) {
  t = Math.min(1, Math.max(0, t));
  for (let i = 1; i < ramp.length; i++) {
    if (t <= ramp[i][0]) {
      const [t0, c0] = ramp[i - 1], [t1, c1] = ramp[i];
      const s = (t - t0) / (t1 - t0);
      return c0.map((v, k) => (v + s * (c1[k] - v)) / 255);
    }
  }
  return ramp[ramp.length - 1][1].map((v) => v / 255);
}

// Class colours (sRGB) by class id: terrainmesh_geometry::classes::COLORS (unknown,
// ground, vegetation, building, road). Tiles carry each vertex's class as _FEATURE_ID_0
// (EXT_mesh_features), which three.js's loader names `_feature_id_0`.
const classColors = [[0, 0, 0], [85, 107, 47], [0, 255, 0], [255, 165, 0], [201, 201, 201]];
const srgbChannelToLinear = (c) => (c <= 0.04045 ? c / 12.92 : Math.pow((c + 0.055) / 1.055, 2.4));
const classLinear = classColors.map((c) => c.map((v) => srgbChannelToLinear(v / 255)));

function srgbToLinear(attr) {
  const out = new Float32Array(attr.count * 3);
  for (let i = 0; i < attr.count; i++) {
    for (let k = 0; k < 3; k++) {
      const c = attr.getComponent(i, k);
      out[i * 3 + k] = srgbChannelToLinear(c);
    }
  }
  return new THREE.BufferAttribute(out, 3);
}

function applyColor(mesh) {
  const g = mesh.geometry;
  g.userData.classed = false;
  if (colorMode === 'semantic' && g.attributes._feature_id_0) {
    const ids = g.attributes._feature_id_0;
    const colors = new Float32Array(ids.count * 3);
    for (let i = 0; i < ids.count; i++) colors.set(classLinear[ids.getX(i)] || classLinear[0], i * 3);
    g.setAttribute('color', new THREE.BufferAttribute(colors, 3));
    mesh.material.vertexColors = true;
    g.userData.classed = true;
  } else if (colorMode === 'elevation') {
    const pos = g.attributes.position;
    const colors = new Float32Array(pos.count * 3);
    const [z0, z1] = state.zRange;
    const v = new THREE.Vector3();
    for (let i = 0; i < pos.count; i++) {
      v.fromBufferAttribute(pos, i).applyMatrix4(mesh.matrixWorld);
      const c = rampColor((v.y - z0) / Math.max(z1 - z0, 1e-6));
      colors.set(c, i * 3);
    }
    g.setAttribute('color', new THREE.BufferAttribute(colors, 3));
    mesh.material.vertexColors = true;
  } else if (g.userData.rgb) {
    g.setAttribute('color', g.userData.rgb);
    mesh.material.vertexColors = true;
  }
  mesh.material.needsUpdate = true;
}

const classNames = ['unknown', 'ground', 'vegetation', 'building', 'road'];

// What the colours mean: the class colours, or the elevation ramp with the map's lowest and
// highest height (the map frame's z, metres).
function renderLegend() {
  const box = document.getElementById('legend');
  box.replaceChildren();
  if (colorMode === 'semantic') {
    for (const [i, name] of classNames.entries()) {
      const row = document.createElement('span');
      row.style.marginRight = '8px';
      row.innerHTML = `<span class="swatch" style="background:rgb(${classColors[i].join(',')})"></span>`;
      row.append(name);
      box.append(row);
    }
    setData('legend', 'classes');
    setData('legendEntries', classNames.length);
  } else if (colorMode === 'elevation') {
    const bar = document.createElement('div');
    bar.className = 'ramp';
    bar.style.background = `linear-gradient(to right, ${ramp.map(([t, c]) => `rgb(${c.join(',')}) ${t * 100}%`).join(', ')})`;
    const ends = document.createElement('div');
    ends.className = 'ends';
    const [z0, z1] = state.zRange;
    for (const z of [z0, z1]) { const s = document.createElement('span'); s.textContent = `${z.toFixed(1)} m`; ends.append(s); }
    box.append(bar, ends);
    setData('legend', 'elevation');
    setData('legendEntries', 2);
  } else {
    setData('legend', '');
    setData('legendEntries', 0);
  }
}

for (const b of document.querySelectorAll('button[data-color]')) {
  // The colouring of ?color= is the one shown pressed.
  b.classList.toggle('on', b.dataset.color === colorMode);
  b.addEventListener('click', () => {
    colorMode = b.dataset.color;
    for (const x of document.querySelectorAll('button[data-color]')) x.classList.toggle('on', x === b);
    tilesGroup.updateMatrixWorld(true);
    tilesGroup.traverse((o) => { if (o.isMesh) applyColor(o); });
    setData('color', colorMode);
    setData('colorPressed', colorMode);
    renderLegend();
  });
}
renderLegend();
setData('color', colorMode);
setData('colorPressed', [...document.querySelectorAll('button[data-color].on')].map((b) => b.dataset.color).join(','));

// ---------- frames: trajectories, frusta, drones ----------

const palette = [0xe6194b, 0x3cb44b, 0x4363d8, 0xf58231, 0x911eb4, 0x46f0f0, 0xf032e6, 0x808000];
const droneColor = new Map();
function colorOf(drone) {
  if (!droneColor.has(drone)) droneColor.set(drone, palette[droneColor.size % palette.length]);
  return droneColor.get(drone);
}

async function refreshFrames() {
  if (state.framesBusy) { state.framesDirty = true; return; }
  state.framesBusy = true;
  state.framesDirty = false;
  try {
    const r = await fetch(authed(`${base}/frames?since=${state.nextFrame}`));
    if (r.ok) {
      const list = await r.json();
      const fetchedAt = performance.now() / 1000;
      for (const f of list) {
        f.fetchedAt = fetchedAt;
        state.frames.push(f);
        state.nextFrame = Math.max(state.nextFrame, f.map_seq + 1);
      }
      if (list.length > 0) drawFrames();
    }
  } catch (e) {
    console.warn('frames', e);
  } finally {
    state.framesBusy = false;
    if (state.framesDirty) setTimeout(refreshFrames, 200);
  }
}

// A drone whose last keyframe reached the merger this long ago is shown as lost.
const LINK_LOST_S = 30;
const ageText = (s) => (s < 90 ? `${s.toFixed(0)} s` : s < 5400 ? `${(s / 60).toFixed(0)} min` : `${(s / 3600).toFixed(1)} h`);

// One row per drone: keyframes and what the merge did with them, and its link: live while
// keyframes keep arriving, lost after LINK_LOST_S without one (re-evaluated every 2 s).
function renderDroneRows() {
  const table = document.getElementById('drones');
  table.replaceChildren();
  const now = performance.now() / 1000;
  const links = [];
  for (const r of state.droneRows || []) {
    const tr = document.createElement('tr');
    tr.innerHTML = `<td><span class="swatch" style="background:#${r.color.toString(16).padStart(6, '0')}"></span></td><td></td><td class="n"></td><td class="n"></td>`;
    tr.children[1].textContent = r.drone;
    tr.children[2].textContent = `${r.n} kf: ${r.merged} added, ${r.duplicates} already covered${r.rejected ? `, ${r.rejected} unusable` : ''}`;
    tr.children[2].title = 'already covered: the map held most of that view, so nothing of it was added';
    let link = 'none since restart';
    if (r.lastReceived) {
      const age = r.lastReceived.received_age_s + (now - r.lastReceived.fetchedAt);
      link = age < LINK_LOST_S ? 'live' : 'lost';
      tr.children[3].textContent = `${link}, #${r.lastSeq} ${ageText(age)} ago`;
    } else {
      tr.children[3].textContent = `last #${r.lastSeq} (before restart)`;
    }
    tr.children[3].classList.toggle('status-live', link === 'live');
    tr.children[3].classList.toggle('status-down', link === 'lost');
    links.push(`${r.drone}:${link}`);
    table.append(tr);
  }
  setData('droneLinks', links.join(','));
  setData('droneDuplicates', (state.droneRows || []).reduce((a, r) => a + r.duplicates, 0));
}
setInterval(renderDroneRows, 2000);

function frustumLines(cam, depth, color) {
  const k = cam.intrinsics;
  const q = new THREE.Quaternion(cam.rotation_xyzw[0], cam.rotation_xyzw[1], cam.rotation_xyzw[2], cam.rotation_xyzw[3]);
  const t = new THREE.Vector3(...cam.position_m);
  const corner = (u, v) => {
    const p = new THREE.Vector3((u - k.cx) / k.fx * depth, (v - k.cy) / k.fy * depth, depth).applyQuaternion(q).add(t);
    return enu(p.x, p.y, p.z);
  };
  const c = enu(t.x, t.y, t.z);
  const a = corner(0, 0), b = corner(k.width, 0), d = corner(k.width, k.height), e = corner(0, k.height);
  const pts = [c, a, c, b, c, d, c, e, a, b, b, d, d, e, e, a];
  return new THREE.LineSegments(new THREE.BufferGeometry().setFromPoints(pts), new THREE.LineBasicMaterial({ color }));
}

function drawFrames() {
  for (const o of [...tracksGroup.children]) { tracksGroup.remove(o); o.geometry.dispose(); o.material.dispose(); }
  const byDrone = new Map();
  let failed = [];
  for (const f of state.frames) {
    if (f.failed) { failed.push(f); continue; }
    if (!byDrone.has(f.drone_id)) byDrone.set(f.drone_id, []);
    byDrone.get(f.drone_id).push(f);
  }
  const rows = [];
  for (const [drone, frames] of byDrone) {
    const color = colorOf(drone);
    const withCamera = frames.filter((f) => f.camera);
    if (withCamera.length > 0) {
      const pts = withCamera.map((f) => enu(...f.camera.position_m));
      if (pts.length > 1) tracksGroup.add(new THREE.Line(new THREE.BufferGeometry().setFromPoints(pts), new THREE.LineBasicMaterial({ color })));
      const last = withCamera[withCamera.length - 1].camera;
      const height = last.position_m[2] - state.zRange[0];
      tracksGroup.add(frustumLines(last, Math.max(5, 0.35 * height), color));
    }
    const last = frames[frames.length - 1];
    const count = (kind) => frames.filter((f) => f.merge === kind).length;
    const merged = count('merged') + count('stacked');
    // When the merger got this drone's latest keyframe (its age when fetched, plus the
    // time since); none for keyframes from before the merger's last start.
    const received = frames.filter((f) => f.received_age_s != null);
    const lastReceived = received.length > 0 ? received[received.length - 1] : null;
    rows.push({
      drone, color, n: frames.length, merged, duplicates: count('duplicate'), rejected: count('rejected'),
      lastSeq: last.drone_seq, lastReceived,
    });
  }
  state.droneRows = rows;
  renderDroneRows();
  const box = document.getElementById('failures');
  box.replaceChildren(...failed.slice(-5).map((f) => { const d = document.createElement('div'); d.textContent = `#${f.map_seq}: ${f.failed}`; return d; }));
  setData('frames', state.frames.length);
  setData('drones', byDrone.size);
  setData('cameras', tracksGroup.children.length);
}

// ---------- map summary and updates ----------

// Pause: the page keeps what it shows; the latest update waits and is shown on resume.
let paused = false;
let heldSummary = null;
document.getElementById('pause').addEventListener('click', (e) => {
  paused = !paused;
  e.target.textContent = paused ? 'resume updates' : 'pause updates';
  e.target.classList.toggle('on', paused);
  setData('paused', paused);
  if (!paused && heldSummary) { const s = heldSummary; heldSummary = null; onSummary(s); }
});
setData('paused', false);

function onSummary(s) {
  if (paused) { heldSummary = s; return; }
  const previous = state.summary;
  state.summary = s;
  const now = performance.now() / 1000;
  state.samples.push([now, s.keyframes]);
  while (state.samples.length > 1 && now - state.samples[0][0] > 10) state.samples.shift();
  const [t0, k0] = state.samples[0];
  const rate = now - t0 > 0.5 ? (s.keyframes - k0) / (now - t0) : 0;
  document.getElementById('keyframes').textContent = s.keyframes;
  const age = s.last_keyframe_age_s;
  document.getElementById('mapState').textContent = `${s.state}${age == null ? '' : ` (last keyframe ${age < 90 ? `${age.toFixed(0)} s` : `${(age / 60).toFixed(0)} min`} ago)`}`;
  setData('mapState', s.state);
  document.getElementById('rate').textContent = `${rate.toFixed(1)} /s`;
  const q = s.ingest;
  const stale = !q || q.stale;
  document.getElementById('queued').textContent = q ? `${q.map.queued} / ${q.queued} of ${q.queue_capacity}` : 'no ingest heard';
  document.getElementById('inflight').textContent = q ? `${q.map.in_flight} / ${q.in_flight}` : '-';
  document.getElementById('workers').textContent = q ? `${q.workers_live}${stale ? ` (status ${q.age_s.toFixed(0)} s old)` : ''}` : '-';
  for (const id of ['queued', 'inflight', 'workers']) document.getElementById(id).classList.toggle('status-down', stale);
  setData('ingestQueued', q ? q.queued : '');
  setData('ingestWorkers', q ? q.workers_live : '');
  document.getElementById('pending').textContent = s.pending;
  document.getElementById('failed').textContent = s.failed;
  document.getElementById('size').textContent = `${s.vertices} / ${s.faces}`;
  const o = s.geodetic_origin;
  document.getElementById('origin').textContent = o ? `${o.latitude_deg.toFixed(6)}, ${o.longitude_deg.toFixed(6)}` : 'local only';
  if (s.bounds) {
    const zRange = [s.bounds.min_m[2], s.bounds.max_m[2]];
    const moved = zRange[0] !== state.zRange[0] || zRange[1] !== state.zRange[1];
    state.zRange = zRange;
    if (moved && colorMode === 'elevation') renderLegend();
  }
  setData('mapVersion', s.version);
  setData('mapFaces', s.faces);
  setData('mapVertices', s.vertices);
  setData('mapKeyframes', s.keyframes);
  if (!previous || previous.version !== s.version || previous.incarnation !== s.incarnation) {
    refreshFrames();
  }
  // The merger may serve a slightly older tile tree while a large map moves on (it
  // rebuilds at most about half the time): ask again until the tileset is this version.
  if (tilesetVersion() !== s.version) refreshTileset();
  if (state.frames.length > 0 && state.nextFrame < s.next_seq) refreshFrames();
}

// The covered area (computed by the merger once per version, `/maps/{map}`): asked again
// at most every 3 s while the version moves.
let areasVersion = null;
let areasBusy = false;
async function refreshAreas() {
  const s = state.summary;
  if (!s || areasBusy || paused || s.version === areasVersion) return;
  areasBusy = true;
  try {
    const r = await fetch(authed(base));
    if (r.ok) {
      const m = await r.json();
      areasVersion = m.version;
      const a = m.covered_area_m2;
      document.getElementById('covered').textContent = a == null ? '-'
        : a >= 1e6 ? `${(a / 1e6).toFixed(2)} km²` : a >= 1e4 ? `${(a / 1e4).toFixed(2)} ha (${a.toFixed(0)} m²)` : `${a.toFixed(0)} m²`;
      setData('coveredM2', a == null ? '' : a);
      setData('coveredVersion', m.version);
    }
  } catch (e) { /* the merger is down: asked again on the next tick */ }
  finally { areasBusy = false; }
}
setInterval(refreshAreas, 3000);

let pollTimer = null;
function startPolling() {
  if (pollTimer) return;
  pollTimer = setInterval(async () => {
    try { const r = await fetch(authed(base)); if (r.ok) onSummary(await r.json()); } catch (e) { /* the merger is down: keep trying */ }
  }, 2000);
}
function stopPolling() { if (pollTimer) { clearInterval(pollTimer); pollTimer = null; } }

const link = document.getElementById('link');
const events = new EventSource(authed(`${base}/events`));
events.addEventListener('map', (e) => { stopPolling(); onSummary(JSON.parse(e.data)); });
events.addEventListener('deleted', () => {
  events.close();
  stopPolling();
  link.textContent = 'map deleted';
  link.className = 'status-down';
  setData('link', 'deleted');
});
events.onopen = () => { link.textContent = 'live'; link.className = 'status-live'; setData('link', 'live'); };
// An event stream the server refuses looks like any other error to EventSource: ask the
// map's entry what the server says, and stop (with the token box) on 401 or 403.
async function refused() {
  try {
    const r = await fetch(authed(base));
    if (r.status === 401 || r.status === 403) return r.status;
  } catch (e) { /* the merger is down: not a refusal */ }
  return 0;
}
events.onerror = async () => {
  const status = await refused();
  if (status) {
    events.close();
    stopPolling();
    link.textContent = status === 401 ? 'unauthorized' : 'forbidden';
    link.className = 'status-down';
    setData('link', link.textContent);
    showTokenBox(status, document.getElementById('panel'), `map ${mapId}`);
    return;
  }
  link.textContent = 'reconnecting (polling)'; link.className = 'status-down'; setData('link', 'polling'); startPolling();
};

// ---------- render loop ----------

window.addEventListener('resize', () => {
  camera.aspect = container.clientWidth / container.clientHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(container.clientWidth, container.clientHeight);
});
let frameCount = 0;
// Scale bar and north arrow: metres per pixel at the orbit target, and where the map's
// north (ENU y, three.js -z) points on screen.
const niceLengths = [1, 2, 5];
function updateScaleAndNorth() {
  const distance = camera.position.distanceTo(controls.target);
  const metresPerPixel = (2 * distance * Math.tan(THREE.MathUtils.degToRad(camera.fov / 2))) / Math.max(container.clientHeight, 1);
  const wanted = 100 * metresPerPixel;
  const decade = Math.pow(10, Math.floor(Math.log10(Math.max(wanted, 1e-6))));
  const length = niceLengths.map((n) => n * decade).filter((l) => l <= wanted).pop() || decade;
  document.getElementById('scalebar-bar').style.width = `${(length / metresPerPixel).toFixed(0)}px`;
  document.getElementById('scalebar-label').textContent = length >= 1000 ? `${length / 1000} km` : `${length} m`;
  setData('scaleBarM', length);
  const a = controls.target.clone().project(camera);
  const b = controls.target.clone().add(enu(0, 1, 0)).project(camera);
  // Screen y grows downwards; 0 degrees: north is up.
  const deg = THREE.MathUtils.radToDeg(Math.atan2(b.x - a.x, (b.y - a.y) * container.clientHeight / Math.max(container.clientWidth, 1)));
  document.getElementById('north-arrow').style.transform = `rotate(${deg.toFixed(1)}deg)`;
  setData('northDeg', deg.toFixed(1));
}

function animate() {
  controls.update();
  if (frameCount % 15 === 0) updateScaleAndNorth();
  if (frameCount++ % 15 === 0) { if (state.tileset) { dropStaleTiles(); selectTiles(); } }
  renderer.render(scene, camera);
  setData('renderedFrames', frameCount);
  requestAnimationFrame(animate);
}
refreshTileset();
animate();
