// bodycap web viewer: one card per suit with a live 3D skeleton (three.js), segment status
// colours, rate/drop/latency figures, calibration buttons, a marker button and a joint-angle plot.
// It only talks to the bodycap HTTP API (docs/api.md); it must never hold more than the newest
// frame per suit (frames are acknowledged as they are drawn, so the server sends only fresh ones).
// The body is drawn where the frame puts it (the pelvis from foot contacts: it walks across the
// grid, the camera follows); "keep centred" draws it with its pelvis over the origin instead.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const API = '/api/v1';
const query = new URLSearchParams(location.search);
if (query.get('token')) localStorage.setItem('bodycap_token', query.get('token'));
const TOKEN = localStorage.getItem('bodycap_token');
const STATUS_COLOURS = { ok: 0x3fb950, uncalibrated: 0xd29922, stale: 0x8b949e, missing: 0xf85149 };
const PLOT_COLOURS = ['#58a6ff', '#f778ba', '#3fb950', '#d29922'];
const PLOT_SECONDS = 10;
const GRID_CELL_M = 0.5;  // the ground grid: 6 m across, 0.5 m cells, moved in whole cells under the body

// Segment geometry of the skeleton presets (skeleton/presets/*.json): parent, axis in the
// segment frame from proximal to distal joint, length as a fraction of body height.
const SEGMENTS = {
  pelvis: [null, [0, 0, 1], 0.096], torso: ['pelvis', [0, 0, 1], 0.192], head: ['torso', [0, 0, 1], 0.182],
  upper_arm_l: ['torso', [0, 0, -1], 0.186], forearm_l: ['upper_arm_l', [0, 0, -1], 0.146], hand_l: ['forearm_l', [0, 0, -1], 0.108],
  upper_arm_r: ['torso', [0, 0, -1], 0.186], forearm_r: ['upper_arm_r', [0, 0, -1], 0.146], hand_r: ['forearm_r', [0, 0, -1], 0.108],
  thigh_l: ['pelvis', [0, 0, -1], 0.245], shank_l: ['thigh_l', [0, 0, -1], 0.246], foot_l: ['shank_l', [1, 0, 0], 0.152],
  thigh_r: ['pelvis', [0, 0, -1], 0.245], shank_r: ['thigh_r', [0, 0, -1], 0.246], foot_r: ['shank_r', [1, 0, 0], 0.152],
};

// read by tests and curious users: roots = the newest frame's pelvis position per suit, drawn = where
// it was drawn (the same, or over the origin when kept centred)
window.bodycap = { frames: {}, calibrations: [], markers: [], renders: 0, roots: {}, drawn: {} };

function authHeaders(extra = {}) {
  return TOKEN ? { ...extra, Authorization: `Bearer ${TOKEN}` } : extra;
}

async function api(path, options = {}) {
  const response = await fetch(API + path, { ...options, headers: authHeaders(options.headers) });
  let body = null;
  try { body = await response.json(); } catch { body = null; }
  return { status: response.status, body };
}

// ---------------------------------------------------------------------------------------------
class SkeletonView {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x0a0e14);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.05, 100);
    this.camera.up.set(0, 0, 1);  // ENU: z up
    this.camera.position.set(2.2, -2.7, 1.5);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.target.set(0, 0, 0.9);
    this.controls.update();
    const grid = new THREE.GridHelper(6, 12, 0x30363d, 0x1c2128);
    grid.rotation.x = Math.PI / 2;  // into the x-y (ground) plane
    this.scene.add(grid);
    this.grid = grid;
    this.scene.add(new THREE.AxesHelper(0.3));
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x223344, 2.0));
    const sun = new THREE.DirectionalLight(0xffffff, 1.5);
    sun.position.set(2, -3, 5);
    this.scene.add(sun);
    this.bones = new Map();
    this.joints = new Map();
    this.unitY = new THREE.Vector3(0, 1, 0);
  }

  material(status) {
    return new THREE.MeshStandardMaterial({ color: STATUS_COLOURS[status] ?? 0xffffff, roughness: 0.6 });
  }

  bone(key) {
    let mesh = this.bones.get(key);
    if (!mesh) {
      mesh = new THREE.Mesh(new THREE.CylinderGeometry(0.022, 0.022, 1, 12), this.material('ok'));
      this.scene.add(mesh);
      this.bones.set(key, mesh);
    }
    return mesh;
  }

  joint(key) {
    let mesh = this.joints.get(key);
    if (!mesh) {
      mesh = new THREE.Mesh(new THREE.SphereGeometry(0.035, 16, 12), this.material('ok'));
      this.scene.add(mesh);
      this.joints.set(key, mesh);
    }
    return mesh;
  }

  placeBone(mesh, a, b, status) {
    const dir = new THREE.Vector3().subVectors(b, a);
    const length = dir.length();
    mesh.visible = length > 1e-4;
    if (!mesh.visible) return;
    mesh.position.copy(a).addScaledVector(dir, 0.5);
    mesh.scale.set(1, length, 1);
    mesh.quaternion.setFromUnitVectors(this.unitY, dir.normalize());
    mesh.material.color.setHex(STATUS_COLOURS[status] ?? 0xffffff);
  }

  // draws the frame; centred: shifted so its pelvis is over the origin; returns the drawn root
  update(frame, heightM, centred) {
    const proximal = {}, distal = {};
    const rootSeg = frame.segments.pelvis || Object.values(frame.segments)[0];
    const shift = new THREE.Vector3();
    if (centred && rootSeg && rootSeg.position.every(Number.isFinite)) {
      shift.set(-rootSeg.position[0], -rootSeg.position[1], 0);
    }
    for (const [name, seg] of Object.entries(frame.segments)) {
      const [w, x, y, z] = seg.orientation;
      const q = new THREE.Quaternion(x, y, z, w);
      const geometry = SEGMENTS[name] || [null, [0, 0, 1], 0.06];
      const axis = new THREE.Vector3(...geometry[1]).applyQuaternion(q);
      proximal[name] = new THREE.Vector3(...seg.position).add(shift);
      distal[name] = proximal[name].clone().addScaledVector(axis, geometry[2] * heightM);
    }
    const seen = new Set();
    for (const [name, seg] of Object.entries(frame.segments)) {
      this.placeBone(this.bone(name), proximal[name], distal[name], seg.status);
      const j = this.joint(name);
      j.position.copy(proximal[name]);
      j.material.color.setHex(STATUS_COLOURS[seg.status] ?? 0xffffff);
      seen.add(name);
      const parent = (SEGMENTS[name] || [])[0];
      if (parent && proximal[parent]) {  // connector: nearest end of the parent to this joint
        const p = proximal[name];
        const anchor = p.distanceTo(distal[parent]) < p.distanceTo(proximal[parent]) ? distal[parent] : proximal[parent];
        this.placeBone(this.bone(name + ':link'), anchor, p, seg.status);
        seen.add(name + ':link');
      }
    }
    for (const [key, mesh] of this.bones) mesh.visible = mesh.visible && seen.has(key);
    const root = proximal.pelvis || Object.values(proximal)[0];
    if (root && Number.isFinite(root.x) && Number.isFinite(root.y)) {  // follow the subject smoothly
      const target = new THREE.Vector3(root.x, root.y, Math.max(0.5, root.z));
      const step = target.clone().sub(this.controls.target).multiplyScalar(0.05);
      this.controls.target.add(step);
      this.camera.position.add(step);
      // the grid stays fixed on the ground, moved by whole cells to stay under the body
      this.grid.position.set(Math.round(root.x / GRID_CELL_M) * GRID_CELL_M,
                             Math.round(root.y / GRID_CELL_M) * GRID_CELL_M, 0);
    }
    return root ? [root.x, root.y, root.z] : null;
  }

  render() {
    const { clientWidth: w, clientHeight: h } = this.canvas;
    if (w && h && (this.canvas.width !== Math.floor(w * this.renderer.getPixelRatio()) ||
                   this.canvas.height !== Math.floor(h * this.renderer.getPixelRatio()))) {
      this.renderer.setSize(w, h, false);
      this.camera.aspect = w / h;
      this.camera.updateProjectionMatrix();
    }
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
  }
}

// ---------------------------------------------------------------------------------------------
class AnglePlot {
  constructor(canvas, select, legend) {
    this.canvas = canvas; this.select = select; this.legend = legend;
    this.history = [];  // [time, {joint: degrees[]}]
    this.names = {};
  }

  push(frame) {
    const joints = {};
    for (const [name, j] of Object.entries(frame.joints || {})) {
      joints[name] = j.degrees;
      if (!this.names[name]) {
        this.names[name] = j.names;
        const option = document.createElement('option');
        option.value = option.textContent = name;
        this.select.appendChild(option);
        if (name.startsWith('knee') && !this.select.dataset.chosen) this.select.value = name;
      }
    }
    this.history.push([frame.time, joints]);
    const cutoff = frame.time - PLOT_SECONDS;
    while (this.history.length && this.history[0][0] < cutoff) this.history.shift();
  }

  draw() {
    const c = this.canvas, ctx = c.getContext('2d');
    const w = c.width = c.clientWidth, h = c.height = c.clientHeight;
    ctx.clearRect(0, 0, w, h);
    const joint = this.select.value;
    if (!joint || !this.history.length) return;
    const t1 = this.history[this.history.length - 1][0], t0 = t1 - PLOT_SECONDS;
    let lo = -10, hi = 10;
    for (const [, j] of this.history) for (const v of j[joint] || []) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    const pad = (hi - lo) * 0.1;
    lo -= pad; hi += pad;
    const y = (v) => h - ((v - lo) / (hi - lo)) * h;
    ctx.strokeStyle = '#30363d'; ctx.fillStyle = '#8b949e'; ctx.font = '11px sans-serif';
    for (const v of [lo + pad, 0, hi - pad]) {
      ctx.beginPath(); ctx.moveTo(0, y(v)); ctx.lineTo(w, y(v)); ctx.stroke();
      ctx.fillText(`${v.toFixed(0)}°`, 4, y(v) - 2);
    }
    const names = this.names[joint] || [];
    names.forEach((_, k) => {
      ctx.strokeStyle = PLOT_COLOURS[k % PLOT_COLOURS.length]; ctx.lineWidth = 2; ctx.beginPath();
      let started = false;
      for (const [t, j] of this.history) {
        const v = (j[joint] || [])[k];
        if (v === undefined) continue;
        const x = ((t - t0) / PLOT_SECONDS) * w;
        if (started) ctx.lineTo(x, y(v)); else { ctx.moveTo(x, y(v)); started = true; }
      }
      ctx.stroke();
    });
    const legendKey = joint + names.join();
    if (this.legend.dataset.key !== legendKey) {
      this.legend.dataset.key = legendKey;
      this.legend.innerHTML = names.map((n, k) => `<span style="color:${PLOT_COLOURS[k % PLOT_COLOURS.length]}">${n}</span>`).join('');
    }
  }
}

// ---------------------------------------------------------------------------------------------
class SuitCard {
  constructor(name) {
    this.name = name;
    const node = document.getElementById('suit-template').content.firstElementChild.cloneNode(true);
    node.dataset.suit = name;
    document.getElementById('suits').appendChild(node);
    this.node = node;
    this.$ = (sel) => node.querySelector(sel);
    this.$('.suit-name').textContent = name;
    const canvas = this.$('canvas.skeleton');
    canvas.id = `skeleton-${name}`;
    this.view = new SkeletonView(canvas);
    this.plot = new AnglePlot(this.$('canvas.plot'), this.$('.joint-select'), this.$('.legend'));
    this.$('.joint-select').addEventListener('change', (e) => { e.target.dataset.chosen = '1'; });
    this.heightM = 1.75;
    this.frame = null;
    this.drawnSeq = -1;
    for (const button of node.querySelectorAll('button[data-pose]')) {
      button.addEventListener('click', () => this.calibrate(button));
    }
    this.$('.mark-form').addEventListener('submit', (e) => { e.preventDefault(); this.mark(); });
    this.centred = this.$('.keep-centred');
    this.centred.addEventListener('change', () => { this.drawnSeq = -1; });
    this.connect();
  }

  connect() {
    const scheme = location.protocol === 'https:' ? 'wss' : 'ws';
    const params = new URLSearchParams({ window: '2' });
    if (TOKEN) params.set('token', TOKEN);
    const ws = new WebSocket(`${scheme}://${location.host}${API}/suits/${this.name}/stream?${params}`);
    ws.onmessage = (event) => {
      const frame = JSON.parse(event.data);
      this.frame = frame;
      this.plot.push(frame);
      window.bodycap.frames[this.name] = (window.bodycap.frames[this.name] || 0) + 1;
      ws.send(JSON.stringify({ ack: frame.seq }));
    };
    ws.onclose = () => { this.ws = null; setTimeout(() => this.connect(), 1000); };
    this.ws = ws;
  }

  async calibrate(button) {
    const pose = button.dataset.pose;
    const out = this.$('.calib-result');
    for (const b of this.node.querySelectorAll('button[data-pose]')) b.disabled = true;
    out.className = 'calib-result muted';
    out.textContent = `${button.textContent}: hold still…`;
    try {
      const { status, body } = await api(`/suits/${this.name}/calibrate`, {
        method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify({ pose }),
      });
      window.bodycap.calibrations.push({ suit: this.name, pose, status });
      if (status === 200) {
        const worst = Math.max(0, ...body.segments.map((s) => s.residual_tilt_deg));
        out.className = 'calib-result ok';
        out.textContent = `${button.textContent} done: ${body.segments.length} segments, worst tilt residual ${worst.toFixed(1)}°`;
      } else {
        out.className = 'calib-result bad';
        const hint = status === 401 || status === 403 ? ' (open this page with ?token=<admin token>)' : '';
        out.textContent = `${button.textContent} refused (${status}): ${body?.message ?? 'no answer'}${hint}`;
      }
    } catch (err) {
      out.className = 'calib-result bad';
      out.textContent = `${button.textContent} failed: ${err}`;
    } finally {
      for (const b of this.node.querySelectorAll('button[data-pose]')) b.disabled = false;
    }
  }

  // a labelled marker in the suit's recording (POST /suits/{suit}/events, admin token), stamped now
  async mark() {
    const input = this.$('.mark-label'), button = this.$('button.mark'), out = this.$('.mark-result');
    const label = input.value.trim() || 'mark';
    button.disabled = true;
    try {
      const { status, body } = await api(`/suits/${this.name}/events`, {
        method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify({ label }),
      });
      window.bodycap.markers.push({ suit: this.name, label, status });
      if (status === 201) {
        out.className = 'mark-result ok';
        out.textContent = `marker "${body.data.label}" at ${new Date(body.time * 1000).toLocaleTimeString()}`;
        input.value = '';
      } else {
        out.className = 'mark-result bad';
        const hint = status === 401 || status === 403 ? ' (open this page with ?token=<admin token>)' : '';
        out.textContent = `marker refused (${status}): ${body?.message ?? 'no answer'}${hint}`;
      }
    } catch (err) {
      out.className = 'mark-result bad';
      out.textContent = `marker failed: ${err}`;
    } finally {
      button.disabled = false;
    }
  }

  showStatus(status) {
    this.heightM = status.height_m;
    const segs = status.segments;
    const lat = segs.map((s) => s.latency_ms).filter((v) => v !== null && v !== undefined).sort((a, b) => a - b);
    const drops = segs.reduce((n, s) => n + Object.values(s.drops || {}).reduce((a, b) => a + b, 0), 0);
    const rates = segs.filter((s) => s.status !== 'missing').map((s) => s.sample_rate_hz);  // live ones
    this.$('.fig-rate').textContent = status.frame_rate_hz.toFixed(0);
    this.$('.fig-latency').textContent = lat.length ? lat[Math.floor(lat.length / 2)].toFixed(1) : '–';
    this.$('.fig-drops').textContent = String(drops);
    this.$('.fig-samples').textContent = rates.length ? (rates.reduce((a, b) => a + b, 0) / rates.length).toFixed(0) : '–';
    this.$('.calib-state').textContent = status.calibration ? `(${status.calibration})` : '(not calibrated)';
    this.$('tbody').innerHTML = segs.map((s) => {
      const d = Object.values(s.drops || {}).reduce((a, b) => a + b, 0);
      const ms = s.latency_ms === null || s.latency_ms === undefined ? '–' : s.latency_ms.toFixed(1);
      // a second source on the segment: its samples are dropped, the server says so (conflict)
      const state = s.conflict ? `${s.status} <strong class="conflict" title="another node publishes on this ` +
        `segment; its samples are dropped">conflict</strong>` : s.status;
      // filter health: heading not corrected by the magnetometer for seconds (or never): it drifts
      const h = s.health;
      const why = h && (h.heading_age_s === null ? 'the magnetometer has never corrected heading'
        : `the magnetometer has not corrected heading for ${h.heading_age_s.toFixed(0)} s`);
      const unobserved = h && h.heading_unobserved ? ` <strong class="unobserved" title="${why}; heading ` +
        `drifts with the gyroscope">heading unobserved</strong>` : '';
      // magnetometer calibration: applied, or stale (made for another clock id: the node restarted)
      const magcal = s.magcal === 'applied' ? ' <span class="magcal" title="a magnetometer calibration corrects ' +
        'this segment\'s samples">mag cal</span>'
        : s.magcal === 'stale' ? ' <strong class="magcal-stale" title="the magnetometer calibration was made for ' +
          'another node start (clock id): not applied; calibrate again">mag cal stale</strong>' : '';
      return `<tr><td><span class="dot s-${s.status}"></span></td><td>${s.name}</td><td>${state}${unobserved}${magcal}</td>` +
             `<td>${s.sample_rate_hz.toFixed(0)}</td><td>${d}</td><td>${ms}</td></tr>`;
    }).join('');
  }

  draw() {
    if (this.frame && this.frame.seq !== this.drawnSeq) {
      const frame = this.frame;
      const drawn = this.view.update(frame, this.heightM, this.centred.checked);
      this.drawnSeq = frame.seq;
      const pelvis = frame.segments.pelvis;
      window.bodycap.roots[this.name] = pelvis ? pelvis.position : null;
      window.bodycap.drawn[this.name] = drawn;
      // how the root is placed: from foot contacts, or why it stays fixed (no feet, not calibrated)
      const note = frame.translation ? `root: ${frame.translation}` : '';
      const out = this.$('.root-note');
      if (out.textContent !== note) out.textContent = note;
    }
    this.view.render();
    this.plot.draw();
  }
}

// ---------------------------------------------------------------------------------------------
const cards = new Map();

async function poll() {
  const badge = document.getElementById('server-status');
  try {
    const { status, body } = await api('/suits');
    if (status !== 200) throw new Error(body?.message || `HTTP ${status}`);
    badge.textContent = 'live'; badge.className = 'pill ok';
    for (const suit of body) {
      if (!cards.has(suit.suit)) cards.set(suit.suit, new SuitCard(suit.suit));
      cards.get(suit.suit).showStatus(suit);
    }
    document.getElementById('no-suits').style.display = body.length ? 'none' : '';
  } catch (err) {
    badge.textContent = `offline: ${err.message}`; badge.className = 'pill bad';
  }
}

async function showServer() {
  const { status, body } = await api('/health');
  if (status === 200) {
    document.getElementById('server-info').textContent =
      `v${body.version}${body.server_id ? ` · server ${body.server_id}` : ''}${body.demo ? ' · demo mode' : ''}`;
  }
}

// The directory: every suit on the zenoh network (GET /api/v1/directory). A suit this server
// owns has its card below; one owned by another server links to that server's viewer (its
// owner_url); an unowned suit (nodes publish, no server owns it) is listed without a link.
async function showDirectory() {
  const { status, body } = await api('/directory');
  if (status !== 200 || !body) return;
  let list = document.getElementById('directory');
  if (!list) {
    list = document.createElement('nav');
    list.id = 'directory';
    list.className = 'muted';
    const main = document.getElementById('suits');
    main.parentNode.insertBefore(list, main);
  }
  window.bodycap.directory = body;
  list.replaceChildren(document.createTextNode(body.suits.length ? 'Suits on the network: ' : ''));
  for (const entry of body.suits) {
    const here = entry.owner === body.server_id;
    let item;
    if (!here && entry.owner_url) {
      item = document.createElement('a');
      item.href = `${entry.owner_url.replace(/\/$/, '')}/`;
    } else {
      item = document.createElement('span');
    }
    item.className = `pill ${entry.state === 'unowned' ? 'bad' : here ? 'ok' : ''}`;
    item.dataset.suit = entry.suit;
    item.textContent = entry.state === 'unowned' ? `${entry.suit} (unowned)`
      : here ? `${entry.suit} (here)` : `${entry.suit} @ ${entry.owner}`;
    list.appendChild(item);
    list.appendChild(document.createTextNode(' '));
  }
}

function loop() {
  for (const card of cards.values()) card.draw();
  window.bodycap.renders += 1;
  document.getElementById('clock').textContent = new Date().toLocaleTimeString();
  requestAnimationFrame(loop);
}

showServer();
poll();
showDirectory();
setInterval(poll, 1000);
setInterval(showDirectory, 5000);
requestAnimationFrame(loop);
