// The live view: draws each frame the station pushes over the WebSocket (read-only).
// Messages: {"type": "plan", "plan": {...}} once on connect, then {"type": "frame", "seq": n,
// "frame": {...}} at most max_rate_hz times a second (schemas: gcs_formation/live/__init__.py).
// For tests: window.liveState = {frames: count rendered, last: the frame last rendered, ...}.
"use strict";

const COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf"];
const NORMS = ["shape", "orientation", "centroid"];
const PLOT_WINDOW_S = 30;      // mission seconds shown by the error plots
const PATH_MAX_POINTS = 20000; // per formation; thinned by half beyond

const liveState = { frames: 0, last: null, seq: null, plan: null, connected: false };
window.liveState = liveState;

let plan = null;
let paths = [];    // per formation: centroid points [x, y, z]
let history = [];  // per formation: {t: [], shape: [], orientation: [], centroid: []}
let bounds = null; // world box seen so far: {x0, x1, y0, y1, z0, z1}

const $ = (id) => document.getElementById(id);
const colour = (i) => COLOURS[i % COLOURS.length];
const num = (v, digits = 3) => (typeof v === "number" && Number.isFinite(v) ? v.toFixed(digits) : "–");

function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
}

// -- the plan: names, obstacles, empty tables ----------------------------------------------
function setPlan(p) {
  plan = p;
  liveState.plan = p;
  paths = p.formations.map(() => []);
  history = p.formations.map(() => ({ t: [], shape: [], orientation: [], centroid: [] }));
  bounds = null;
  for (const o of p.obstacles) grow(obstacleBox(o));
  $("plan-name").textContent = p.name;
  $("end").textContent = num(p.end_s, 1);
  $("sep-limit").textContent = num(p.min_separation_m, 2) + " m";
  const body = $("norms").tBodies[0];
  body.replaceChildren();
  p.formations.forEach((name, i) => {
    const row = el("tr", { "data-formation": name });
    const th = el("th");
    const sw = el("span", { class: "swatch" });
    sw.style.background = colour(i);
    th.append(sw, name);
    row.append(th);
    for (const norm of NORMS) {
      row.append(el("td", { id: `norm-${i}-${norm}`, "data-formation": name, "data-norm": norm }, "–"));
    }
    body.append(row);
  });
  const list = $("obstacles");
  list.replaceChildren();
  for (const o of p.obstacles) {
    list.append(el("li", { "data-obstacle": o.name }, `${o.name}: ${describeObstacle(o)}`));
  }
  if (!p.obstacles.length) list.append(el("li", {}, "none"));
}

function describeObstacle(o) {
  if (o.kind === "sphere") {
    return `sphere at (${o.centre_enu_m.map((c) => num(c, 1)).join(", ")}), r ${num(o.radius_m, 2)} m, margin ${num(o.margin_m, 2)} m`;
  }
  const z = o.z_min_m === null && o.z_max_m === null ? "" : `, z ${o.z_min_m ?? "-∞"} to ${o.z_max_m ?? "∞"}`;
  return `cylinder at (${num(o.x_m, 1)}, ${num(o.y_m, 1)}), r ${num(o.radius_m, 2)} m${z}, margin ${num(o.margin_m, 2)} m`;
}

function obstacleBox(o) {
  const r = o.radius_m + o.margin_m;
  if (o.kind === "sphere") {
    const [x, y, z] = o.centre_enu_m;
    return { x0: x - r, x1: x + r, y0: y - r, y1: y + r, z0: z - r, z1: z + r };
  }
  return { x0: o.x_m - r, x1: o.x_m + r, y0: o.y_m - r, y1: o.y_m + r, z0: o.z_min_m ?? 0, z1: o.z_max_m ?? 0 };
}

function grow(box) {
  if (!bounds) { bounds = { ...box }; return; }
  for (const k of ["x0", "y0", "z0"]) bounds[k] = Math.min(bounds[k], box[k]);
  for (const k of ["x1", "y1", "z1"]) bounds[k] = Math.max(bounds[k], box[k]);
}

function growPoints(points) {
  for (const p of points) {
    if (p && p.every(Number.isFinite)) grow({ x0: p[0], x1: p[0], y0: p[1], y1: p[1], z0: p[2], z1: p[2] });
  }
}

// -- a frame -------------------------------------------------------------------------------
function render(frame) {
  $("t").textContent = num(frame.t, 2);
  $("stage").textContent = frame.stage ?? "–";
  $("phase").textContent = frame.phase ?? "–";
  const formations = frame.formations || [];
  formations.forEach((f, i) => {
    if (i >= paths.length) return;
    growPoints(f.positions_enu);
    growPoints(f.reference_enu);
    record(i, frame.t, f);
    (f.norms || []).forEach((v, k) => {
      const cell = $(`norm-${i}-${NORMS[k]}`);
      if (!cell) return;
      cell.textContent = num(v, 4);
      cell.dataset.value = String(v);
    });
  });
  renderLinks(frame.links || []);
  renderSeparation(frame.separation);
  drawView($("top"), formations, 0, 1);
  drawView($("side"), formations, 0, 2);
  NORMS.forEach((norm) => drawPlot($(`plot-${norm}`), norm));
}

function record(i, t, f) {
  const c = centroid(f.positions_enu);
  const path = paths[i];
  const last = path[path.length - 1];
  if (c && (!last || Math.hypot(c[0] - last[0], c[1] - last[1], c[2] - last[2]) > 0.01)) {
    path.push(c);
    if (path.length > PATH_MAX_POINTS) paths[i] = path.filter((_, k) => k % 2 === 0);
  }
  const h = history[i];
  if (h.t.length && t < h.t[h.t.length - 1]) for (const k in h) h[k].length = 0; // time went back
  h.t.push(t);
  NORMS.forEach((norm, k) => h[norm].push(f.norms ? f.norms[k] : null));
  let drop = 0;
  while (drop < h.t.length && h.t[drop] < t - PLOT_WINDOW_S) drop++;
  if (drop) for (const k in h) h[k].splice(0, drop);
}

function centroid(points) {
  if (!points || !points.length || !points.every((p) => p && p.every(Number.isFinite))) return null;
  return [0, 1, 2].map((k) => points.reduce((s, p) => s + p[k], 0) / points.length);
}

function renderLinks(links) {
  const body = $("links").tBodies[0];
  body.replaceChildren();
  for (const link of links) {
    const lost = link.state !== "ok";
    const row = el("tr", { "data-link": link.name });
    row.append(el("td", {}, link.name), el("td", { class: lost ? "bad" : "good" }, link.state),
      el("td", {}, num(link.silence_s, 2)));
    body.append(row);
  }
}

function renderSeparation(sep) {
  const min = $("sep-min");
  if (!sep) {
    min.textContent = "–";
    $("sep-pair").textContent = $("sep-clearance").textContent = $("sep-obstacle").textContent = "";
    return;
  }
  min.textContent = num(sep.min_m, 2) + " m";
  min.dataset.value = String(sep.min_m);
  min.className = plan && sep.min_m < plan.min_separation_m ? "bad" : "good";
  $("sep-pair").textContent = (sep.pair || []).join(" – ");
  const clearance = $("sep-clearance");
  clearance.textContent = sep.clearance_m === null || sep.clearance_m === undefined ? "–" : num(sep.clearance_m, 2) + " m";
  clearance.className = sep.clearance_m !== null && sep.clearance_m < 0 ? "bad" : "";
  $("sep-obstacle").textContent = sep.obstacle ?? "";
}

// -- drawing -------------------------------------------------------------------------------
function fit(canvas) {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
  const h = Math.max(1, Math.round(canvas.clientHeight * dpr));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  return { ctx, w: w / dpr, h: h / dpr };
}

// A world-to-canvas map with equal scales on both axes over the bounds seen so far.
function projector(w, h, a, b) {
  const keys = ["x", "y", "z"];
  let lo = [bounds ? bounds[keys[a] + "0"] : -1, bounds ? bounds[keys[b] + "0"] : -1];
  let hi = [bounds ? bounds[keys[a] + "1"] : 1, bounds ? bounds[keys[b] + "1"] : 1];
  if (b === 2) lo[1] = Math.min(lo[1], 0);
  const span = Math.max(hi[0] - lo[0], hi[1] - lo[1], 2) * 1.15;
  const mid = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2];
  if (b === 2) mid[1] = lo[1] + span / 2 - Math.min(0.5, (span - (hi[1] - lo[1])) / 2); // ground near the bottom
  const s = Math.min(w, h) / span;
  return { s, at: (p) => [w / 2 + (p[a] - mid[0]) * s, h / 2 - (p[b] - mid[1]) * s] };
}

function drawView(canvas, formations, a, b) {
  const { ctx, w, h } = fit(canvas);
  const view = projector(w, h, a, b);
  drawGrid(ctx, w, h, view, a, b);
  if (plan) for (const o of plan.obstacles) drawObstacle(ctx, view, o, b === 2);
  paths.forEach((path, i) => {
    ctx.strokeStyle = colour(i);
    ctx.globalAlpha = 0.6;
    ctx.lineWidth = 1.5;
    polyline(ctx, path.map(view.at), false);
    ctx.globalAlpha = 1;
  });
  formations.forEach((f, i) => {
    ctx.strokeStyle = colour(i);
    ctx.setLineDash([5, 4]);
    if (f.reference_enu) polyline(ctx, f.reference_enu.map(view.at), true);
    ctx.setLineDash([]);
    ctx.fillStyle = colour(i);
    for (const p of f.positions_enu || []) {
      if (!p || !p.every(Number.isFinite)) continue;
      const [x, y] = view.at(p);
      ctx.beginPath();
      ctx.arc(x, y, 4.5, 0, 2 * Math.PI);
      ctx.fill();
    }
  });
}

function drawGrid(ctx, w, h, view, a, b) {
  const step = niceStep(Math.min(w, h) / view.s / 6);
  ctx.strokeStyle = "#eceff2";
  ctx.fillStyle = "#8a939c";
  ctx.lineWidth = 1;
  ctx.font = "10px system-ui, sans-serif";
  const origin = view.at([0, 0, 0]);
  for (let k = -60; k <= 60; k++) {
    const x = origin[0] + k * step * view.s;
    const y = origin[1] - k * step * view.s;
    if (x >= 0 && x <= w) { line(ctx, x, 0, x, h); ctx.fillText(fmtTick(k * step), x + 2, h - 3); }
    if (y >= 0 && y <= h) { line(ctx, 0, y, w, y); ctx.fillText(fmtTick(k * step), 2, y - 2); }
  }
  ctx.strokeStyle = "#c5ccd3";
  line(ctx, origin[0], 0, origin[0], h);
  line(ctx, 0, origin[1], w, origin[1]);
}

function drawObstacle(ctx, view, o, side) {
  ctx.lineWidth = 1;
  if (o.kind === "sphere" || !side) {
    const centre = o.kind === "sphere" ? o.centre_enu_m : [o.x_m, o.y_m, 0];
    const [x, y] = view.at(centre);
    ctx.fillStyle = "rgba(120, 128, 136, 0.45)";
    ctx.beginPath();
    ctx.arc(x, y, o.radius_m * view.s, 0, 2 * Math.PI);
    ctx.fill();
    ctx.strokeStyle = "#78808a";
    ctx.setLineDash([2, 3]);
    ctx.beginPath();
    ctx.arc(x, y, (o.radius_m + o.margin_m) * view.s, 0, 2 * Math.PI);
    ctx.stroke();
    ctx.setLineDash([]);
    label(ctx, o.name, x, y);
    return;
  }
  // A cylinder from the side: a rectangle, open ends drawn to the canvas's edge.
  const z0 = o.z_min_m ?? -1e4;
  const z1 = o.z_max_m ?? 1e4;
  const rect = (r, dz) => {
    const [xa, ya] = view.at([o.x_m - r, 0, z1 + dz]);
    const [xb, yb] = view.at([o.x_m + r, 0, z0 - dz]);
    return [xa, ya, xb - xa, yb - ya];
  };
  ctx.fillStyle = "rgba(120, 128, 136, 0.45)";
  ctx.fillRect(...rect(o.radius_m, 0));
  ctx.strokeStyle = "#78808a";
  ctx.setLineDash([2, 3]);
  ctx.strokeRect(...rect(o.radius_m + o.margin_m, o.margin_m));
  ctx.setLineDash([]);
  const [x, y] = view.at([o.x_m, 0, Math.min(z1, bounds ? bounds.z1 : z1)]);
  label(ctx, o.name, x, y);
}

function drawPlot(canvas, norm) {
  const { ctx, w, h } = fit(canvas);
  const pad = { l: 44, r: 8, t: 6, b: 18 };
  let t1 = 0;
  let top = 0;
  for (const hist of history) {
    if (hist.t.length) t1 = Math.max(t1, hist.t[hist.t.length - 1]);
    for (const v of hist[norm]) if (Number.isFinite(v)) top = Math.max(top, v);
  }
  const t0 = Math.max(0, t1 - PLOT_WINDOW_S);
  const span = Math.max(t1 - t0, 1);
  top = top > 0 ? top * 1.1 : 1;
  const X = (t) => pad.l + ((t - t0) / span) * (w - pad.l - pad.r);
  const Y = (v) => h - pad.b - (v / top) * (h - pad.t - pad.b);
  ctx.font = "10px system-ui, sans-serif";
  ctx.fillStyle = "#8a939c";
  ctx.strokeStyle = "#eceff2";
  ctx.lineWidth = 1;
  const vstep = niceStep(top / 4);
  for (let v = 0; v <= top; v += vstep) { line(ctx, pad.l, Y(v), w - pad.r, Y(v)); ctx.fillText(fmtTick(v), 2, Y(v) + 3); }
  const tstep = niceStep(span / 6);
  for (let t = Math.ceil(t0 / tstep) * tstep; t <= t1; t += tstep) { line(ctx, X(t), pad.t, X(t), h - pad.b); ctx.fillText(fmtTick(t) + " s", X(t) + 2, h - 5); }
  history.forEach((hist, i) => {
    ctx.strokeStyle = colour(i);
    ctx.lineWidth = 1.5;
    polyline(ctx, hist.t.map((t, k) => [X(t), Number.isFinite(hist[norm][k]) ? Y(hist[norm][k]) : NaN]), false);
  });
}

function polyline(ctx, points, closed) {
  ctx.beginPath();
  let pen = false;
  for (const [x, y] of points) {
    if (!Number.isFinite(x) || !Number.isFinite(y)) { pen = false; continue; }
    if (pen) ctx.lineTo(x, y); else ctx.moveTo(x, y);
    pen = true;
  }
  if (closed) ctx.closePath();
  ctx.stroke();
}

function line(ctx, x0, y0, x1, y1) { ctx.beginPath(); ctx.moveTo(x0, y0); ctx.lineTo(x1, y1); ctx.stroke(); }
function label(ctx, text, x, y) { ctx.fillStyle = "#4a525a"; ctx.fillText(text, x + 4, y - 4); }
function fmtTick(v) { return Math.abs(v) < 1e-9 ? "0" : String(+v.toPrecision(3)); }
function niceStep(raw) {
  const p = 10 ** Math.floor(Math.log10(Math.max(raw, 1e-9)));
  const m = raw / p;
  return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
}

// -- the connection --------------------------------------------------------------------------
let retryMs = 1000; // after a close: 1, 2, 4, 8, 10, 10 ... s; back to 1 s once connected

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${scheme}://${location.host}/ws`);
  const conn = $("conn");
  ws.onopen = () => {
    retryMs = 1000;
    liveState.connected = true;
    conn.textContent = "connected";
    conn.className = "conn up";
  };
  ws.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.type === "plan") {
      setPlan(message.plan);
    } else if (message.type === "frame" && plan) {
      render(message.frame);
      liveState.seq = message.seq;
      liveState.last = message.frame;
      liveState.frames += 1;
    }
  };
  ws.onclose = (event) => {
    liveState.connected = false;
    conn.textContent = event.code === 1001 ? "closed by the station, retrying" : "disconnected, retrying";
    conn.className = "conn down";
    setTimeout(connect, retryMs);
    retryMs = Math.min(retryMs * 2, 10000);
  };
}

connect();
