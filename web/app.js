// fieldpilot operator page. Plain JavaScript, no dependencies: reads /api/v1/lab once, then
// lives on the /api/v1/events stream (state + world at 20 Hz, mode/failsafe/rejected events).
// Coordinates are NED metres; the top view draws north up, east right.
'use strict';

const API = '/api/v1';
const SVGNS = 'http://www.w3.org/2000/svg';
const TRAIL_S = 15;   // trail length, s
const PLOT_S = 20;    // live plot window, s

const app = {
  lab: { geofence: null, waypoints: null, vehicles: [], token_required: false },
  vehicles: [],            // latest state event
  world: { bodies: [] },   // latest world event
  hist: new Map(),         // name -> [{t, n, e, d, dist, speed}]
  selected: null,
  clicked: null,           // [n, e] from a click on the top view
  view: { n: 0, e: 0, scale: 60 },   // centre (m) and px per metre
  fitted: false,
  token: sessionStorage.getItem('fieldpilot-token'),
  busy: false,
  identify: null,
  gains: null,
  targetChosen: false,
};

const $ = (id) => document.getElementById(id);

// ---------- HTTP ----------

async function call(method, path, body) {
  const headers = { 'Content-Type': 'application/json' };
  if (app.token) headers['Authorization'] = 'Bearer ' + app.token;
  // The daemon takes only JSON for anything that changes state, `{}` when there is nothing to say
  // (so no form or text/plain request from another page can command a vehicle).
  if (body === undefined && method === 'POST') body = {};
  const r = await fetch(API + path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  let json = null;
  try { json = await r.json(); } catch (_) { /* empty body */ }
  return { status: r.status, ok: r.ok, json };
}

function say(text, kind) {
  const m = $('message');
  m.textContent = text;
  m.className = kind || '';
}

async function command(cmd, body) {
  const name = app.selected;
  if (!name || app.busy) return;
  app.busy = true;
  updateButtons();
  say(`${cmd} ${name}…`, '');
  try {
    const r = await call('POST', `/vehicles/${encodeURIComponent(name)}/${cmd}`, body);
    if (r.ok) {
      say(`${cmd}: accepted by ${name}`, 'ok');
    } else {
      const err = r.json || {};
      say(`${cmd} refused (${r.status} ${err.error || ''}): ${err.message || 'no reason given'}`, 'error');
      if (r.status === 401) askToken('The daemon needs its API token for commands:');
    }
    return r.ok;
  } catch (e) {
    say(`${cmd}: the daemon did not answer (${e})`, 'error');
    return false;
  } finally {
    app.busy = false;
    updateButtons();
  }
}

// ---------- modal (token, emergency-stop confirmation) ----------

function modal(text, withInput) {
  return new Promise((resolve) => {
    $('modal-text').textContent = text;
    const input = $('modal-input');
    input.hidden = !withInput;
    input.value = '';
    $('modal').hidden = false;
    (withInput ? input : $('modal-cancel')).focus();
    const done = (ok) => {
      $('modal').hidden = true;
      $('modal-ok').onclick = $('modal-cancel').onclick = input.onkeydown = null;
      resolve(ok ? (withInput ? input.value : true) : null);
    };
    $('modal-ok').onclick = () => done(true);
    $('modal-cancel').onclick = () => done(false);
    input.onkeydown = (ev) => { if (ev.key === 'Enter') done(true); };
  });
}

async function askToken(text) {
  const t = await modal(text || 'This daemon needs an API token for commands. Token:', true);
  if (t) {
    app.token = t;
    sessionStorage.setItem('fieldpilot-token', t);
  }
}

// ---------- state ----------

function vehicleState(name) { return app.vehicles.find((v) => v.name === name); }

const ALLOWED = {
  takeoff: ['landed'],
  hover: ['hovering', 'tracking', 'failsafe'],
  track: ['hovering', 'tracking'],
  land: ['taking_off', 'hovering', 'tracking', 'failsafe'],
};

function trackTarget() {
  const sel = $('target').value;
  if (sel === 'point') {
    if (!app.clicked) return null;
    const alt = parseFloat($('altitude').value);
    return { point: [app.clicked[0], app.clicked[1], -(Number.isFinite(alt) ? alt : 1.0)] };
  }
  if (sel === 'waypoints') {
    const w = app.lab.waypoints;
    return w ? { waypoints: w.points, dwell_s: w.dwell_s, loop: w.loop } : null;
  }
  if (sel.startsWith('body:')) return { body: sel.slice(5) };
  return null;
}

function updateButtons() {
  const v = vehicleState(app.selected);
  const mode = v ? v.mode : 'disconnected';
  const can = (k) => !app.busy && ALLOWED[k].includes(mode);
  // The daemon refuses a take-off until the vehicle's EKF has had its mocap pose for a second.
  const settled = !!v && !!v.mocap && (v.mocap.forwarded_s || 0) >= 1.0;
  $('btn-takeoff').disabled = !can('takeoff') || !settled;
  $('btn-takeoff').title = can('takeoff') && !settled ? 'waiting until the vehicle has had its mocap pose for a second' : '';
  $('btn-hover').disabled = !can('hover');
  $('btn-land').disabled = !can('land');
  $('btn-track').disabled = !can('track') || trackTarget() === null;
  $('btn-estop').disabled = app.busy || !v || mode === 'disconnected';
  $('selected-name').textContent = app.selected || '–';
  $('tune-name').textContent = app.selected || '–';
  const running = !!app.identify && app.identify.state === 'running';
  $('btn-identify').disabled = app.busy || mode !== 'hovering' || running;
  const t = identifiedGains(), g = app.gains && app.gains.gains;
  const applied = !!t && !!g && ['lambda1', 'damping_ratio', 'lag_s', 'plant_gain', 'eta3'].every((k) => t[k] === g[k]);
  $('btn-apply-gains').disabled = app.busy || !t || applied || !['landed', 'hovering'].includes(mode);
}

// ---------- tuning: the in-flight identification and its gains ----------

/// The selected vehicle's identification and gains in force, from the daemon.
async function refreshTune() {
  const name = app.selected;
  if (!name) return;
  const path = `/vehicles/${encodeURIComponent(name)}`;
  try {
    const [i, g] = await Promise.all([call('GET', `${path}/identify`), call('GET', `${path}/gains`)]);
    if (name !== app.selected) return;
    app.identify = i.ok ? i.json : null;
    app.gains = g.ok ? g.json : null;
  } catch (_) {
    return;
  }
  showTune();
}

/// The gains the identification derived, when it gives any.
function identifiedGains() {
  const i = app.identify;
  return i && i.state === 'done' && i.horizontal && i.horizontal.gains ? i.horizontal.gains : null;
}

function showTune() {
  const i = app.identify, g = app.gains;
  let text = 'identification: none';
  if (i && i.state === 'running') text = `identification: running, ${i.legs} legs inside ±${i.box_m} m…`;
  else if (i && i.state === 'aborted') text = `identification aborted: ${i.reason}`;
  else if (i && i.state === 'done') {
    const h = i.horizontal || {}, id = h.identified || {}, m = id.model, t = h.gains;
    text = m
      ? `identified (horizontal): lag ${fmt(m.tau_s, 3)} s, dead time ${fmt(m.dead_time_s, 3)} s, gain ${fmt(m.gain, 2)}, fit ${fmt(m.fit_pct, 1)} %`
      : `identification: no model (${id.refused || 'refused'})`;
    if (m) text += t ? ` → λ1 ${fmt(t.lambda1, 2)}` : ' → no gains within the margins';
  }
  $('identify-result').textContent = text;
  $('gains-now').textContent = g && g.gains
    ? `gains (${g.source}): λ1 ${fmt(g.gains.lambda1, 2)}, ζ ${fmt(g.gains.damping_ratio, 2)}, lag ${fmt(g.gains.lag_s, 3)} s, K ${fmt(g.gains.plant_gain, 2)}, η3 ${fmt(g.gains.eta3, 2)}`
    : 'gains: –';
  updateButtons();
}

async function identify() {
  const box = parseFloat($('identify-box').value);
  if (await command('identify', Number.isFinite(box) ? { box_m: box } : {})) refreshTune();
}

async function applyGains() {
  const t = identifiedGains(), name = app.selected;
  if (!t) return;
  const ok = await modal(`Apply the identified gains to ${name}: λ1 ${fmt(t.lambda1, 2)}, ζ ${fmt(t.damping_ratio, 2)}, lag ${fmt(t.lag_s, 3)} s, K ${fmt(t.plant_gain, 2)}, η3 ${fmt(t.eta3, 2)}? They hold until the daemon stops (the configuration file is not changed).`, false);
  if (!ok) { say('gains not applied', ''); return; }
  if (await command('gains', { source: 'identify' })) refreshTune();
}

function updateTargets() {
  const sel = $('target');
  const want = [];
  for (const b of app.world.bodies) {
    if (b.role === 'target' || b.role === 'unused') want.push(['body:' + b.name, `body: ${b.name}`]);
  }
  for (const v of app.vehicles) {
    if (v.name !== app.selected) want.push(['body:' + v.name, `vehicle: ${v.name}`]);
  }
  want.push(['point', 'clicked point']);
  if (app.lab.waypoints) want.push(['waypoints', `waypoints (${app.lab.waypoints.points.length})`]);
  const have = Array.from(sel.options).map((o) => o.value).join('|');
  if (have === want.map((w) => w[0]).join('|')) return;
  const keep = sel.value;
  sel.innerHTML = '';
  for (const [value, text] of want) {
    const o = document.createElement('option');
    o.value = value;
    o.textContent = text;
    sel.appendChild(o);
  }
  // Keep the operator's choice; until there is one, default to the first target body.
  if (app.targetChosen && want.some((w) => w[0] === keep)) sel.value = keep;
  else sel.value = want[0][0];
}

function recordHistory(now) {
  for (const v of app.vehicles) {
    if (!v.position_ned) continue;
    let h = app.hist.get(v.name);
    if (!h) { h = []; app.hist.set(v.name, h); }
    const p = v.position_ned, vel = v.velocity_ned || [0, 0, 0];
    const dist = v.goal ? Math.hypot(p[0] - v.goal[0], p[1] - v.goal[1], p[2] - v.goal[2]) : null;
    h.push({ t: now, n: p[0], e: p[1], d: p[2], dist, speed: Math.hypot(vel[0], vel[1], vel[2]) });
    while (h.length && h[0].t < now - Math.max(TRAIL_S, PLOT_S)) h.shift();
  }
  for (const b of app.world.bodies) {
    if (b.role !== 'target' || !b.tracked) continue;
    const key = 'body:' + b.name;
    let h = app.hist.get(key);
    if (!h) { h = []; app.hist.set(key, h); }
    h.push({ t: now, n: b.position_ned[0], e: b.position_ned[1], d: b.position_ned[2] });
    while (h.length && h[0].t < now - TRAIL_S) h.shift();
  }
}

// ---------- drawing ----------

function el(parent, key, tag, attrs) {
  let e = parent.querySelector(`[data-key="${key}"]`);
  if (!e) {
    e = document.createElementNS(SVGNS, tag);
    e.setAttribute('data-key', key);
    parent.appendChild(e);
  }
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  e.__seen = true;
  return e;
}

function sweep(svg) {
  for (const e of Array.from(svg.children)) {
    if (!e.__seen) e.remove();
    else e.__seen = false;
  }
}

function topXY(n, e) {
  const svg = $('top');
  const w = svg.clientWidth, h = svg.clientHeight;
  return [w / 2 + (e - app.view.e) * app.view.scale, h / 2 - (n - app.view.n) * app.view.scale];
}

function topNE(x, y) {
  const svg = $('top');
  const w = svg.clientWidth, h = svg.clientHeight;
  return [app.view.n - (y - h / 2) / app.view.scale, app.view.e + (x - w / 2) / app.view.scale];
}

function sideXY(e, alt) {
  const svg = $('side');
  const w = svg.clientWidth, h = svg.clientHeight;
  const s = Math.min(app.view.scale, (h - 20) / 3);  // 3 m of altitude always fits
  return [w / 2 + (e - app.view.e) * app.view.scale, h - 12 - alt * s];
}

function fit() {
  const pts = [];
  const f = app.lab.geofence;
  if (f) pts.push([f.min[0], f.min[1]], [f.max[0], f.max[1]]);
  for (const b of app.world.bodies) pts.push([b.position_ned[0], b.position_ned[1]]);
  if (app.lab.waypoints) for (const p of app.lab.waypoints.points) pts.push([p[0], p[1]]);
  if (!pts.length) return;
  const ns = pts.map((p) => p[0]), es = pts.map((p) => p[1]);
  const [n0, n1, e0, e1] = [Math.min(...ns), Math.max(...ns), Math.min(...es), Math.max(...es)];
  const svg = $('top');
  app.view.n = (n0 + n1) / 2;
  app.view.e = (e0 + e1) / 2;
  // Half a metre of margin all round.
  app.view.scale = Math.max(5, Math.min(400, svg.clientWidth / (e1 - e0 + 1), svg.clientHeight / (n1 - n0 + 1)));
  app.fitted = true;
}

function fmt(x, digits) { return x === null || x === undefined ? '–' : Number(x).toFixed(digits); }

function drawTop() {
  const svg = $('top');
  const s = app.view.scale;
  const f = app.lab.geofence;
  // A 1 m grid.
  const [n0, e0] = topNE(0, svg.clientHeight), [n1, e1] = topNE(svg.clientWidth, 0);
  let path = '';
  for (let e = Math.ceil(e0); e <= e1 && e1 - e0 < 400; e++) { const [x] = topXY(0, e); path += `M${x} 0V${svg.clientHeight}`; }
  for (let n = Math.ceil(n0); n <= n1 && n1 - n0 < 400; n++) { const [, y] = topXY(n, 0); path += `M0 ${y}H${svg.clientWidth}`; }
  el(svg, 'grid', 'path', { d: path, stroke: '#222a33', 'stroke-width': 1, fill: 'none' });
  const [ox, oy] = topXY(0, 0);
  el(svg, 'axes', 'path', { d: `M${ox} ${oy}v${-0.5 * s}M${ox} ${oy}h${0.5 * s}`, stroke: '#556', 'stroke-width': 2 });
  el(svg, 'axis-n', 'text', { x: ox + 3, y: oy - 0.5 * s - 3 }).textContent = 'N';
  el(svg, 'axis-e', 'text', { x: ox + 0.5 * s + 3, y: oy + 4 }).textContent = 'E';
  if (f) {
    const [x0, y0] = topXY(f.max[0], f.min[1]);
    el(svg, 'fence', 'rect', { x: x0, y: y0, width: (f.max[1] - f.min[1]) * s, height: (f.max[0] - f.min[0]) * s,
      fill: 'none', stroke: '#8b96a3', 'stroke-dasharray': '6 4', 'stroke-width': 1.5 });
  }
  const wps = app.lab.waypoints;
  if (wps) {
    const pts = wps.points.map((p) => topXY(p[0], p[1]));
    const loop = wps.loop && pts.length > 2 ? 'Z' : '';
    el(svg, 'wp-path', 'path', { d: 'M' + pts.map((p) => p.join(' ')).join('L') + loop, stroke: '#a371f7',
      'stroke-dasharray': '3 5', fill: 'none', 'stroke-width': 1.2 });
    pts.forEach((p, i) => {
      el(svg, `wp-${i}`, 'rect', { x: p[0] - 5, y: p[1] - 5, width: 10, height: 10, fill: '#a371f7', class: 'waypoint' });
      el(svg, `wp-label-${i}`, 'text', { x: p[0] + 7, y: p[1] - 6 }).textContent = `${i + 1}`;
    });
  }
  const influence = Math.max(0, ...app.lab.vehicles.map((v) => v.influence_m || 0));
  const safe = Math.max(0, ...app.lab.vehicles.map((v) => v.safe_distance_m || 0));
  for (const b of app.world.bodies) {
    const [x, y] = topXY(b.position_ned[0], b.position_ned[1]);
    const k = 'body-' + b.name;
    if (b.role === 'obstacle') {
      const r = b.radius_m || 0;
      el(svg, k + '-pstar', 'circle', { cx: x, cy: y, r: (r + influence) * s, fill: 'none', stroke: '#e5484d', 'stroke-opacity': 0.25, 'stroke-dasharray': '2 6' });
      el(svg, k + '-safe', 'circle', { cx: x, cy: y, r: (r + safe) * s, fill: 'none', stroke: '#e5484d', 'stroke-opacity': 0.6, 'stroke-dasharray': '4 3' });
      el(svg, k, 'circle', { cx: x, cy: y, r: Math.max(3, r * s), fill: '#e5484d', 'fill-opacity': b.tracked ? 0.8 : 0.3, class: 'obstacle', 'data-name': b.name });
      el(svg, k + '-label', 'text', { x: x + 8, y: y + 14 }).textContent = b.name;
    } else if (b.role === 'target') {
      const h = app.hist.get('body:' + b.name) || [];
      if (h.length > 1) el(svg, k + '-trail', 'path', { d: 'M' + h.map((p) => topXY(p.n, p.e).join(' ')).join('L'), stroke: '#f0b429', 'stroke-opacity': 0.5, fill: 'none' });
      el(svg, k, 'path', { d: `M${x} ${y - 8}L${x + 8} ${y}L${x} ${y + 8}L${x - 8} ${y}Z`, fill: '#f0b429', 'fill-opacity': b.tracked ? 1 : 0.3,
        class: 'target', 'data-name': b.name, 'data-n': b.position_ned[0], 'data-e': b.position_ned[1], 'data-alt': -b.position_ned[2] });
      el(svg, k + '-label', 'text', { x: x + 10, y: y - 8 }).textContent = b.name + (b.tracked ? '' : ' (lost)');
    } else if (b.role === 'unused') {
      el(svg, k, 'circle', { cx: x, cy: y, r: 3, fill: '#8b96a3' });
    }
  }
  for (const v of app.vehicles) {
    const k = 'veh-' + v.name;
    if (!v.position_ned) continue;
    const h = app.hist.get(v.name) || [];
    const recent = h.filter((p) => p.t >= performance.now() / 1000 - TRAIL_S);
    if (recent.length > 1) el(svg, k + '-trail', 'path', { d: 'M' + recent.map((p) => topXY(p.n, p.e).join(' ')).join('L'), stroke: '#4c9aff', 'stroke-opacity': 0.6, fill: 'none', 'stroke-width': 1.5 });
    if (v.goal) {
      const [gx, gy] = topXY(v.goal[0], v.goal[1]);
      el(svg, k + '-goal', 'path', { d: `M${gx - 6} ${gy - 6}L${gx + 6} ${gy + 6}M${gx - 6} ${gy + 6}L${gx + 6} ${gy - 6}`, stroke: '#3fb950', 'stroke-width': 2 });
    }
    const [x, y] = topXY(v.position_ned[0], v.position_ned[1]);
    const yaw = v.yaw_rad || 0;   // from north towards east
    const r = Math.max(6, (app.lab.vehicles.find((c) => c.name === v.name) || {}).radius_m * s || 6);
    const hx = x + Math.sin(yaw) * (r + 10), hy = y - Math.cos(yaw) * (r + 10);
    const g = el(svg, k, 'g', { class: 'vehicle', 'data-name': v.name, 'data-mode': v.mode,
      'data-n': v.position_ned[0].toFixed(3), 'data-e': v.position_ned[1].toFixed(3), 'data-alt': (-v.position_ned[2]).toFixed(3) });
    el(g, 'body', 'circle', { cx: x, cy: y, r, fill: '#4c9aff', 'fill-opacity': 0.35, stroke: v.name === app.selected ? '#fff' : '#4c9aff', 'stroke-width': 2 });
    el(g, 'heading', 'path', { d: `M${x} ${y}L${hx} ${hy}`, stroke: '#fff', 'stroke-width': 2.5 });
    el(g, 'label', 'text', { x: x + r + 4, y: y + r + 10 }).textContent = `${v.name} ${(-v.position_ned[2]).toFixed(2)} m`;
  }
  if (app.clicked) {
    const [x, y] = topXY(app.clicked[0], app.clicked[1]);
    el(svg, 'clicked', 'circle', { cx: x, cy: y, r: 7, fill: 'none', stroke: '#fff', 'stroke-width': 2 });
  }
  sweep(svg);
}

function drawSide() {
  const svg = $('side');
  const w = svg.clientWidth;
  const [, y0] = sideXY(0, 0);
  el(svg, 'floor', 'path', { d: `M0 ${y0}H${w}`, stroke: '#556', 'stroke-width': 2 });
  for (const a of [1, 2]) {
    const [, y] = sideXY(0, a);
    el(svg, `alt-${a}`, 'path', { d: `M0 ${y}H${w}`, stroke: '#222a33' });
    el(svg, `alt-label-${a}`, 'text', { x: 4, y: y - 2 }).textContent = `${a} m`;
  }
  const f = app.lab.geofence;
  if (f) {
    const [, yc] = sideXY(0, -f.min[2]);
    el(svg, 'ceiling', 'path', { d: `M0 ${yc}H${w}`, stroke: '#8b96a3', 'stroke-dasharray': '6 4' });
  }
  for (const b of app.world.bodies) {
    if (b.role !== 'target' && b.role !== 'obstacle') continue;
    const [x, y] = sideXY(b.position_ned[1], -b.position_ned[2]);
    el(svg, 'side-' + b.name, 'circle', { cx: x, cy: y, r: 4, fill: b.role === 'target' ? '#f0b429' : '#e5484d' });
  }
  for (const v of app.vehicles) {
    if (!v.position_ned) continue;
    const [x, y] = sideXY(v.position_ned[1], -v.position_ned[2]);
    el(svg, 'side-veh-' + v.name, 'circle', { cx: x, cy: y, r: 6, fill: '#4c9aff', class: 'vehicle-side', 'data-name': v.name, 'data-alt': (-v.position_ned[2]).toFixed(3) });
  }
  sweep(svg);
}

function plotPath(h, key, t0, w, hgt, max) {
  const pts = h.filter((p) => p[key] !== null && p.t >= t0).map((p) => `${((p.t - t0) / PLOT_S * w).toFixed(1)} ${(hgt - Math.min(p[key], max) / max * (hgt - 2)).toFixed(1)}`);
  return pts.length > 1 ? 'M' + pts.join('L') : '';
}

function card(v) {
  let c = document.querySelector(`.card[data-name="${CSS.escape(v.name)}"]`);
  if (!c) {
    c = document.createElement('div');
    c.className = 'card';
    c.dataset.name = v.name;
    c.innerHTML = `<div class="head"><span class="name"></span><span class="mode"></span><span class="armed"></span></div>
      <dl></dl><svg class="plot"><path class="dist" stroke="#3fb950" fill="none"/><path class="speed" stroke="#4c9aff" fill="none"/></svg>
      <div class="plot-legend"><span class="good">— distance to goal</span> (0–<span class="dmax"></span> m) · <span style="color:#4c9aff">— speed</span> (0–<span class="smax"></span> m/s), last ${PLOT_S} s</div>`;
    c.querySelector('.name').textContent = v.name;
    c.onclick = () => select(v.name);
    $('vehicles').appendChild(c);
  }
  c.classList.toggle('selected', v.name === app.selected);
  const mode = c.querySelector('.mode');
  mode.textContent = v.mode.replace('_', ' ') + (v.failsafe ? ` (${v.failsafe.replace('_', ' ')})` : '');
  mode.className = 'mode ' + v.mode;
  c.dataset.mode = v.mode;
  c.querySelector('.armed').textContent = v.armed ? 'ARMED' : 'disarmed';
  c.querySelector('.armed').className = 'armed ' + (v.armed ? 'warnc' : '');
  const l = v.link || {}, m = v.mocap || {};
  const cls = (ok) => (ok ? 'good' : 'badc');
  const rate = app.world.mocap ? app.world.mocap.rate_hz : null;
  const p = v.position_ned;
  const rows = [
    ['vehicle', `mode ${v.vehicle_mode || '–'} (its own heartbeat)`],
    ['link', `<span class="${cls(l.connected)}">${l.connected ? 'connected' : 'lost'}</span> · heartbeat ${fmt(l.heartbeat_age_s, 1)} s · loss ${fmt(l.loss_pct, 1)} %${(l.foreign_messages || l.garbage_bytes) ? ` · ignored ${l.foreign_messages || 0} foreign msgs, ${l.garbage_bytes || 0} bad bytes` : ''}${l.spoofed_messages ? ` · <span class="badc">${l.spoofed_messages} spoofed</span>` : ''}${l.same_id_stations ? ` · <span class="badc">another ground station uses our MAVLink ids</span>` : ''}`],
    ['mocap', `<span class="${cls(m.tracked)}">${m.tracked ? 'tracked' : 'not tracked'}</span> · age ${m.age_s === null || m.age_s === undefined ? '–' : (m.age_s * 1000).toFixed(0) + ' ms'} · ${fmt(rate, 0)} Hz`],
    ['position', p ? `N ${fmt(p[0], 2)} E ${fmt(p[1], 2)} alt ${fmt(-p[2], 2)} m` : '–'],
    ['goal', v.goal ? `N ${fmt(v.goal[0], 2)} E ${fmt(v.goal[1], 2)} alt ${fmt(-v.goal[2], 2)} m` : '–'],
    ['battery', v.battery ? `${fmt(v.battery.voltage_v, 2)} V` : '–'],
  ];
  c.querySelector('dl').innerHTML = rows.map(([k, val]) => `<dt>${k}</dt><dd>${val}</dd>`).join('');
  const svg = c.querySelector('.plot');
  const h = app.hist.get(v.name) || [];
  const t0 = performance.now() / 1000 - PLOT_S;
  const dmax = Math.max(1, ...h.map((x) => x.dist || 0));
  const smax = Math.max(0.5, ...h.map((x) => x.speed || 0));
  const w = svg.clientWidth || 300, hh = svg.clientHeight || 56;
  svg.querySelector('.dist').setAttribute('d', plotPath(h, 'dist', t0, w, hh, dmax));
  svg.querySelector('.speed').setAttribute('d', plotPath(h, 'speed', t0, w, hh, smax));
  c.querySelector('.dmax').textContent = dmax.toFixed(1);
  c.querySelector('.smax').textContent = smax.toFixed(1);
}

function drawCards() {
  for (const v of app.vehicles) card(v);
  for (const c of Array.from(document.querySelectorAll('.card'))) {
    if (!app.vehicles.some((v) => v.name === c.dataset.name)) c.remove();
  }
}

let frameQueued = false;
function redraw() {
  if (frameQueued) return;
  frameQueued = true;
  requestAnimationFrame(() => {
    frameQueued = false;
    if (!app.fitted && (app.world.bodies.length || app.lab.geofence)) fit();
    drawTop();
    drawSide();
    drawCards();
    updateTargets();
    updateButtons();
  });
}

function select(name) {
  const changed = app.selected !== name;
  app.selected = name;
  if (changed) {
    app.identify = app.gains = null;
    refreshTune();
  }
  redraw();
}

function logEvent(text, kind) {
  const li = document.createElement('li');
  li.textContent = `${new Date().toLocaleTimeString()} ${text}`;
  if (kind) li.className = kind;
  const log = $('log');
  log.prepend(li);
  while (log.children.length > 100) log.lastChild.remove();
}

// ---------- events ----------

function connect() {
  const es = new EventSource(API + '/events');
  es.onopen = () => { $('link-status').textContent = 'live'; $('link-status').className = 'pill ok'; };
  es.onerror = () => { $('link-status').textContent = 'daemon unreachable – retrying'; $('link-status').className = 'pill bad'; };
  es.addEventListener('state', (ev) => {
    app.vehicles = JSON.parse(ev.data);
    if (!app.selected && app.vehicles.length) select(app.vehicles[0].name);
    recordHistory(performance.now() / 1000);
    redraw();
  });
  es.addEventListener('world', (ev) => {
    app.world = JSON.parse(ev.data);
    const r = app.world.mocap ? app.world.mocap.rate_hz : 0;
    $('mocap-status').textContent = `mocap ${r.toFixed(0)} Hz`;
    $('mocap-status').className = 'pill ' + (r > 0 ? 'ok' : 'bad');
  });
  es.addEventListener('mode', (ev) => {
    const m = JSON.parse(ev.data);
    logEvent(`${m.vehicle}: ${m.from} → ${m.to}`, m.to === 'failsafe' || m.to === 'disconnected' ? 'warn' : '');
  });
  es.addEventListener('failsafe', (ev) => {
    const m = JSON.parse(ev.data);
    logEvent(`${m.vehicle}: FAILSAFE ${m.failsafe} (now ${m.mode})`, 'bad');
  });
  es.addEventListener('rejected', (ev) => {
    const m = JSON.parse(ev.data);
    logEvent(`${m.vehicle}: ${m.command} refused – ${m.message}`, 'bad');
  });
}

// ---------- input ----------

function setupInput() {
  const svg = $('top');
  const pointers = new Map();
  let drag = null, pinch = null;
  svg.addEventListener('pointerdown', (ev) => {
    svg.setPointerCapture(ev.pointerId);
    pointers.set(ev.pointerId, [ev.offsetX, ev.offsetY]);
    if (pointers.size === 1) drag = { x: ev.offsetX, y: ev.offsetY, n: app.view.n, e: app.view.e, moved: false };
    if (pointers.size === 2) {
      const [a, b] = Array.from(pointers.values());
      pinch = { d: Math.hypot(a[0] - b[0], a[1] - b[1]), scale: app.view.scale };
      drag = null;
    }
  });
  svg.addEventListener('pointermove', (ev) => {
    if (!pointers.has(ev.pointerId)) return;
    pointers.set(ev.pointerId, [ev.offsetX, ev.offsetY]);
    if (pinch && pointers.size === 2) {
      const [a, b] = Array.from(pointers.values());
      const d = Math.hypot(a[0] - b[0], a[1] - b[1]);
      app.view.scale = Math.min(1000, Math.max(5, pinch.scale * d / Math.max(pinch.d, 1)));
      redraw();
    } else if (drag) {
      const dx = ev.offsetX - drag.x, dy = ev.offsetY - drag.y;
      if (Math.hypot(dx, dy) > 5) drag.moved = true;
      if (drag.moved) {
        app.view.e = drag.e - dx / app.view.scale;
        app.view.n = drag.n + dy / app.view.scale;
        redraw();
      }
    }
  });
  const up = (ev) => {
    if (drag && !drag.moved && pointers.size === 1) {
      const [n, e] = topNE(ev.offsetX, ev.offsetY);
      app.clicked = [Math.round(n * 100) / 100, Math.round(e * 100) / 100];
      $('clicked').textContent = `clicked point: N ${app.clicked[0].toFixed(2)} E ${app.clicked[1].toFixed(2)}`;
      $('target').value = 'point';
      app.targetChosen = true;
      redraw();
    }
    pointers.delete(ev.pointerId);
    if (pointers.size < 2) pinch = null;
    if (pointers.size === 0) drag = null;
  };
  svg.addEventListener('pointerup', up);
  svg.addEventListener('pointercancel', (ev) => { pointers.delete(ev.pointerId); drag = null; pinch = null; });
  svg.addEventListener('wheel', (ev) => {
    ev.preventDefault();
    zoomAt(ev.deltaY < 0 ? 1.2 : 1 / 1.2, ev.offsetX, ev.offsetY);
  }, { passive: false });
  $('zoom-in').onclick = () => zoomAt(1.25);
  $('zoom-out').onclick = () => zoomAt(0.8);
  $('zoom-fit').onclick = () => { fit(); redraw(); };

  $('btn-takeoff').onclick = () => command('takeoff', { altitude_m: parseFloat($('altitude').value) });
  $('btn-hover').onclick = () => command('hover');
  $('btn-land').onclick = () => command('land');
  $('btn-identify').onclick = identify;
  $('btn-apply-gains').onclick = applyGains;
  // While an identification runs, its state every second.
  setInterval(() => { if (app.identify && app.identify.state === 'running') refreshTune(); }, 1000);
  $('btn-track').onclick = () => {
    const target = trackTarget();
    if (!target) { say('choose a target (or click a point on the top view)', 'error'); return; }
    command('track', { target, standoff_m: parseFloat($('standoff').value) || 0, face_target: $('face').checked });
  };
  $('btn-estop').onclick = async () => {
    const name = app.selected;
    const ok = await modal(`EMERGENCY STOP ${name}: the motors stop at once and the vehicle falls. Confirm?`, false);
    if (ok) command('emergency-stop', { confirm: true });
    else say('emergency stop cancelled', '');
  };
  $('target').onchange = () => { app.targetChosen = true; updateButtons(); };
  document.addEventListener('keydown', (ev) => {
    if (!$('modal').hidden) { if (ev.key === 'Escape') $('modal-cancel').click(); return; }
    if (ev.target instanceof HTMLInputElement || ev.target instanceof HTMLSelectElement) return;
    const k = ev.key.toLowerCase();
    if (k === 'l' && !$('btn-land').disabled) command('land');
    else if (k === 'h' && !$('btn-hover').disabled) command('hover');
    else if (/^[1-9]$/.test(k) && app.vehicles[+k - 1]) select(app.vehicles[+k - 1].name);
  });
  window.addEventListener('resize', redraw);
}

function zoomAt(factor, x, y) {
  const svg = $('top');
  if (x === undefined) { x = svg.clientWidth / 2; y = svg.clientHeight / 2; }
  const [n, e] = topNE(x, y);
  app.view.scale = Math.min(1000, Math.max(5, app.view.scale * factor));
  const [n2, e2] = topNE(x, y);
  app.view.n += n - n2;
  app.view.e += e - e2;
  redraw();
}

async function main() {
  setupInput();
  try {
    const r = await call('GET', '/lab');
    if (r.ok && r.json) app.lab = r.json;
  } catch (e) {
    say(`cannot read the lab layout: ${e}`, 'error');
  }
  if (app.lab.token_required && !app.token) await askToken();
  connect();
  redraw();
}

main();
