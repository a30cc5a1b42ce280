// The playground: load a problem, draw a 2-D view of it, run it against this service's own API.
// Plain canvas code, no library. Sets are drawn as their slice through x0 (the unplotted coordinates
// at x0's values), which for a box is its projection.
"use strict";

const $ = (id) => document.getElementById(id);
const PROBLEM_FIELDS = ["system", "horizon", "input_set", "safe_set", "target_set", "tube"];
const COLORS = {safe: "#d8ecd8", safeEdge: "#3a7d3a", target: "rgba(40,110,220,0.25)", targetEdge: "#2860c0",
                reach: "rgba(150,60,200,0.28)", reachEdge: "#8a2fc0", ok: "rgba(30,140,60,0.28)",
                bad: "rgba(210,40,40,0.45)", nominal: "#111", x0: "#e08000"};

const state = {examples: {}, job: null, request: null, dims: [0, 1], result: null, runs: null, reach: null, value: null,
               view: null};

class ApiError extends Error {
  constructor(status, body) {
    super(body && body.message ? body.message : `HTTP ${status}`);
    this.status = status;
    this.code = body && body.code;
    this.detail = (body && body.detail) || [];
  }
}

async function api(method, path, body) {
  const headers = {Accept: "application/json"};
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const token = $("token").value.trim();
  if (token) headers.Authorization = `Bearer ${token}`;
  const response = await fetch(path, {method, headers, body: body === undefined ? undefined : JSON.stringify(body)});
  const data = await response.json().catch(() => null);
  if (!response.ok) throw new ApiError(response.status, data);
  return data;
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

// A job with progress: submit, poll until it ends, return its result (Cancel: DELETE the job).
async function runJob(body, what) {
  const created = await api("POST", "/v1/jobs", body);
  state.job = created.id;
  showProgress(0, `${what}: queued`);
  for (let wait = 50; ; wait = Math.min(wait * 1.5, 500)) {
    const job = await api("GET", `/v1/jobs/${created.id}`);
    showProgress(job.progress, `${what}: ${job.status}`);
    if (job.status === "succeeded") return job.result;
    if (["failed", "cancelled", "interrupted"].includes(job.status)) {
      throw new ApiError(job.status, job.error || {message: `job ${job.status}`});
    }
    await sleep(wait);
  }
}

function showProgress(fraction, text) {
  $("progress-row").hidden = fraction === null;
  if (fraction === null) state.job = null;
  $("progress").value = fraction || 0;
  $("progress-text").textContent = text || "";
}

function showError(err) {
  const box = $("error");
  box.textContent = "";
  if (!err) return;
  const head = document.createElement("p");
  head.textContent = err instanceof ApiError ? `${err.status}${err.code ? " " + err.code : ""}: ${err.message}`
                                             : String(err);
  box.append(head);
  for (const d of err.detail || []) {
    const line = document.createElement("p");
    line.className = "field";
    const field = document.createElement("code");
    field.textContent = d.field;
    line.append(field, ` ${d.msg}`);
    box.append(line);
  }
}

function busy(on) {
  for (const id of ["run", "reach", "apply", "example"]) $(id).disabled = on;
  document.body.dataset.state = on ? "running" : "ready";
}

// --- the problem ---------------------------------------------------------------------------------

const n = () => state.request.x0.length;
const x0 = () => state.request.x0;

function problemFields(req) {
  const out = {};
  for (const k of PROBLEM_FIELDS) if (req[k] !== undefined && req[k] !== null) out[k] = req[k];
  return out;
}

function setRequest(req) {
  if (!req || typeof req !== "object") throw new Error("the request must be a JSON object");
  if (Array.isArray(req.x0) && Array.isArray(req.x0[0])) req.x0 = req.x0[0];   // a batch: its first state
  if (!Array.isArray(req.x0) || req.x0.length < 2) throw new Error("the playground draws requests with one x0 of n >= 2 entries");
  state.request = req;
  if (req.method) $("method").value = req.method;
  const names = Array.from({length: n()}, (_, i) => `x${i + 1}`);
  for (const [id, pick] of [["dim-x", 0], ["dim-y", 1]]) {
    $(id).replaceChildren(...names.map((label, i) => new Option(label, i)));
    $(id).value = pick;
  }
  state.dims = [0, 1];
  clearResults();
  writeRequest();
  draw();
}

function writeRequest() {
  $("request").value = JSON.stringify(state.request, null, 1);
}

function clearResults() {
  state.result = state.runs = state.reach = state.value = null;
  for (const id of ["lower-bound", "estimate", "status", "timing", "runs", "reach-info"]) $(id).textContent = "";
  showError(null);
}

// A set as half-spaces {h, g}: h . x <= g.
function halfspaces(set) {
  if (!set) return [];
  if (set.H) return set.H.map((h, i) => ({h, g: set.g[i]}));
  const rows = [];
  set.lower.forEach((lo, i) => {
    const e = set.lower.map((_, j) => (j === i ? 1 : 0));
    if (set.upper[i] !== null) rows.push({h: e, g: set.upper[i]});
    if (lo !== null) rows.push({h: e.map((v) => -v), g: -lo});
  });
  return rows;
}

// The slice of a set through x0 in the plotted coordinates, clipped to `box`: a polygon [[a, b], ...].
function slice(set, box) {
  const [dx, dy] = state.dims;
  let poly = [[box[0], box[2]], [box[1], box[2]], [box[1], box[3]], [box[0], box[3]]];
  for (const {h, g} of halfspaces(set)) {
    let c = g;
    h.forEach((v, i) => { if (i !== dx && i !== dy) c -= v * x0()[i]; });
    const a = h[dx], b = dx === dy ? 0 : h[dy];
    poly = clip(poly, a, b, c);
    if (!poly.length) break;
  }
  return poly;
}

// Sutherland-Hodgman: the part of a polygon with a x + b y <= c.
function clip(poly, a, b, c) {
  const out = [];
  const side = (p) => a * p[0] + b * p[1] - c;
  poly.forEach((p, i) => {
    const q = poly[(i + 1) % poly.length];
    const sp = side(p), sq = side(q);
    if (sp <= 0) out.push(p);
    if ((sp < 0 && sq > 0) || (sp > 0 && sq < 0)) {
      const t = sp / (sp - sq);
      out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
    }
  });
  return out;
}

function bounds(points) {
  const b = [Infinity, -Infinity, Infinity, -Infinity];
  for (const [a, c] of points) {
    if (!isFinite(a) || !isFinite(c)) continue;
    b[0] = Math.min(b[0], a); b[1] = Math.max(b[1], a); b[2] = Math.min(b[2], c); b[3] = Math.max(b[3], c);
  }
  return b;
}

// --- drawing -------------------------------------------------------------------------------------

function targetSet(req) { return req.target_set || (req.tube && req.tube[req.tube.length - 1]); }
function safeSet(req) { return req.safe_set || (req.tube && req.tube[0]); }

function computeView() {
  const big = 1e6, far = [-big, big, -big, big];
  const [dx, dy] = state.dims;
  const pts = [[x0()[dx], x0()[dy]]];
  const target = slice(targetSet(state.request), far);
  const safe = slice(safeSet(state.request), far);
  pts.push(...target);
  if (state.runs) state.runs.trajectories.forEach((run) => pts.push(...run));
  if (state.reach) pts.push(...state.reach.polygon);
  const sb = bounds(safe);
  if (sb[1] - sb[0] < big && sb[3] - sb[2] < big) pts.push([sb[0], sb[2]], [sb[1], sb[3]]);
  const b = bounds(pts);
  const w = Math.max(b[1] - b[0], 1e-6), h = Math.max(b[3] - b[2], 1e-6);
  const pad = 0.08;
  return [b[0] - pad * w, b[1] + pad * w, b[2] - pad * h, b[3] + pad * h];
}

function transform(canvas, box) {
  const m = 46;
  const sx = (canvas.width - 2 * m) / (box[1] - box[0]), sy = (canvas.height - 2 * m) / (box[3] - box[2]);
  return {
    px: (p) => [m + (p[0] - box[0]) * sx, canvas.height - m - (p[1] - box[2]) * sy],
    world: (x, y) => [box[0] + (x - m) / sx, box[2] + (canvas.height - m - y) / sy],
  };
}

function polygon(ctx, t, poly, fill, stroke) {
  if (poly.length < 2) return;
  ctx.beginPath();
  poly.forEach((p, i) => { const [x, y] = t.px(p); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
  ctx.closePath();
  if (fill) { ctx.fillStyle = fill; ctx.fill(); }
  if (stroke) { ctx.strokeStyle = stroke; ctx.lineWidth = 2; ctx.stroke(); }
}

function path(ctx, t, pts, color, width) {
  ctx.beginPath();
  pts.forEach((p, i) => { const [x, y] = t.px(p); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
  ctx.strokeStyle = color;
  ctx.lineWidth = width;
  ctx.stroke();
}

function heat(v) {   // 0 -> pale yellow, 1 -> dark red
  const r = Math.round(255 - 90 * v), g = Math.round(245 - 215 * v), b = Math.round(200 - 170 * v);
  return `rgba(${r},${g},${b},0.7)`;
}

function drawHeatmap(ctx, t) {
  const vf = state.value, [dx, dy] = state.dims;
  if (!vf || vf.axes.length < 2 || dx === dy || Math.max(dx, dy) > 1) return;
  const [ax, ay] = vf.axes, swap = dx === 1;
  const cell = (axis, i) => [i ? (axis[i - 1] + axis[i]) / 2 : axis[0], i + 1 < axis.length ? (axis[i] + axis[i + 1]) / 2 : axis[i]];
  ax.forEach((_, i) => ay.forEach((_, j) => {
    const v = vf.values[i][j];
    if (v <= 0.002) return;
    const [x0c, x1c] = cell(ax, i), [y0c, y1c] = cell(ay, j);
    const [a, b] = swap ? [[y0c, x0c], [y1c, x1c]] : [[x0c, y0c], [x1c, y1c]];
    const [pa, pb] = [t.px(a), t.px(b)];
    ctx.fillStyle = heat(v);
    ctx.fillRect(pa[0], pb[1], pb[0] - pa[0] + 0.5, pa[1] - pb[1] + 0.5);
  }));
}

function axes(ctx, t, box, labels) {
  ctx.strokeStyle = "#999";
  ctx.lineWidth = 1;
  ctx.strokeRect(...t.px([box[0], box[3]]), ...[t.px([box[1], 0])[0] - t.px([box[0], 0])[0],
                                                t.px([0, box[2]])[1] - t.px([0, box[3]])[1]]);
  ctx.fillStyle = "#333";
  ctx.font = "12px sans-serif";
  for (let k = 0; k <= 4; k++) {
    const a = box[0] + (k / 4) * (box[1] - box[0]), b = box[2] + (k / 4) * (box[3] - box[2]);
    const [xa, ya] = t.px([a, box[2]]), [xb, yb] = t.px([box[0], b]);
    ctx.fillText(tick(a, box[1] - box[0]), xa - 12, ya + 15);
    ctx.fillText(tick(b, box[3] - box[2]), xb - 42, yb + 4);
  }
  ctx.fillText(labels[0], ctx.canvas.width / 2, ctx.canvas.height - 6);
  ctx.fillText(labels[1], 6, 16);
}

function tick(v, span) {
  if (Math.abs(v) < 1e-9 * span) return "0";
  return Math.abs(v) >= 1000 || Math.abs(v) < 0.01 ? v.toExponential(1) : v.toPrecision(3);
}

function draw() {
  const canvas = $("plot"), ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (!state.request) return;
  const box = computeView();
  state.view = {box, t: transform(canvas, box)};
  const t = state.view.t, [dx, dy] = state.dims;
  polygon(ctx, t, slice(safeSet(state.request), box), COLORS.safe, COLORS.safeEdge);
  drawHeatmap(ctx, t);
  polygon(ctx, t, slice(targetSet(state.request), box), COLORS.target, COLORS.targetEdge);
  if (state.reach) polygon(ctx, t, state.reach.polygon, COLORS.reach, COLORS.reachEdge);
  if (state.runs) {
    state.runs.trajectories.forEach((run, i) => { if (state.runs.safe[i]) path(ctx, t, run, COLORS.ok, 1); });
    state.runs.trajectories.forEach((run, i) => { if (!state.runs.safe[i]) path(ctx, t, run, COLORS.bad, 1); });
    path(ctx, t, state.runs.nominal, COLORS.nominal, 2.5);
    for (const p of state.runs.nominal) { const [x, y] = t.px(p); ctx.fillStyle = COLORS.nominal; ctx.fillRect(x - 2, y - 2, 4, 4); }
  }
  const [x, y] = t.px([x0()[dx], x0()[dy]]);
  ctx.beginPath();
  ctx.arc(x, y, 6, 0, 2 * Math.PI);
  ctx.fillStyle = COLORS.x0;
  ctx.fill();
  ctx.fillStyle = "#000";
  ctx.fillText("x0", x + 8, y - 8);
  axes(ctx, t, box, [`x${dx + 1}`, `x${dy + 1}`]);
  drawInputs();
}

// The input set (first one or two inputs) with the plan's inputs u_0..u_{N-1}.
function drawInputs() {
  const canvas = $("inputs"), ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const set = state.request.input_set, r = state.result;
  const plan = r && (r.input_sequence || (r.policy && r.policy.offsets));
  const m = set.H ? set.H[0].length : set.lower.length, N = state.request.horizon;
  const hs = halfspaces(set);
  const far = 1e6;
  let poly, pts, labels;
  if (m === 1) {   // the interval against the step k
    let lo = -far, hi = far;
    for (const {h, g} of hs) { if (h[0] > 0) hi = Math.min(hi, g / h[0]); if (h[0] < 0) lo = Math.max(lo, g / h[0]); }
    poly = [[-0.5, lo], [N - 0.5, lo], [N - 0.5, hi], [-0.5, hi]];
    pts = plan ? plan.map((u, k) => [k, u[0]]) : [];
    labels = ["step k", "u"];
  } else {         // the slice u_3.. = 0 of the first two inputs
    poly = [[-far, -far], [far, -far], [far, far], [-far, far]];
    for (const {h, g} of hs) poly = clip(poly, h[0], h[1], g);
    pts = plan ? plan.map((u) => [u[0], u[1]]) : [];
    labels = ["u1", "u2"];
  }
  const b = bounds([...poly.filter((p) => Math.abs(p[0]) < far && Math.abs(p[1]) < far), ...pts, [0, 0]]);
  const w = Math.max(b[1] - b[0], 1e-6), h = Math.max(b[3] - b[2], 1e-6);
  const box = [b[0] - 0.1 * w, b[1] + 0.1 * w, b[2] - 0.15 * h, b[3] + 0.15 * h];
  const t = transform(canvas, box);
  polygon(ctx, t, poly.map((p) => [Math.max(box[0], Math.min(box[1], p[0])), Math.max(box[2], Math.min(box[3], p[1]))]),
          "#eee3c8", "#a08040");
  if (pts.length) path(ctx, t, pts, "#444", 1);
  ctx.fillStyle = "#c05000";
  for (const p of pts) { const [x, y] = t.px(p); ctx.fillRect(x - 3, y - 3, 6, 6); }
  axes(ctx, t, box, labels);
  ctx.fillText(plan ? (r.input_sequence ? "input set and plan" : "input set and policy offsets") : "input set", 60, 16);
}

// --- running -------------------------------------------------------------------------------------

function fmt(v, digits = 4) { return v === null || v === undefined ? "-" : Number(v).toFixed(digits); }

async function run() {
  busy(true);
  clearResults();
  draw();
  try {
    const body = structuredClone(state.request);
    body.method = $("method").value;
    body.options = {...(body.options || {})};
    if (body.method === "dp") body.options.return_value_function = true;
    else delete body.options.return_value_function;
    const answer = await runJob(body, "query");
    const r = answer.results[0];
    state.result = r;
    $("lower-bound").textContent = r.lower_bound === null ? "" : String(r.lower_bound);
    $("estimate").textContent = r.value !== null && r.value !== undefined ? `${fmt(r.value)} (DP grid value)` : fmt(r.estimate);
    $("status").textContent = `${r.status}${r.bound_source ? ` (${r.bound_source})` : ""}${r.message ? `: ${r.message}` : ""}`;
    const tm = answer.timing;
    $("timing").textContent = `${fmt(tm.total_s, 3)} s total (queue ${fmt(tm.queue_s, 3)}, precompute ${fmt(tm.precompute_s, 3)}, solve ${fmt(tm.solve_s, 3)})`;
    state.value = answer.grid && answer.grid.value_function;
    if (r.input_sequence || r.policy) await sampleRuns();
    else $("runs").textContent = "none: the DP answers with a grid policy, not a plan";
    showProgress(null);
  } catch (err) {
    showProgress(null);
    showError(err);
  } finally {
    draw();
    busy(false);
  }
}

async function sampleRuns() {
  const r = state.result;
  if (!r || !(r.input_sequence || r.policy)) return;
  const body = {...problemFields(state.request), x0: x0(), samples: Number($("samples").value) || 300, seed: 1,
                coordinates: [...new Set(state.dims)]};
  if (r.policy) body.policy = r.policy;
  else body.input_sequence = r.input_sequence;
  const out = await api("POST", "/v1/trajectories", body);
  const pick = (s) => state.dims.map((d) => s[out.coordinates.indexOf(d)]);
  state.runs = {trajectories: out.trajectories.map((run) => run.map(pick)), nominal: out.nominal.map(pick), safe: out.safe};
  const safe = out.safe.filter(Boolean).length;
  $("runs").textContent = `${safe} of ${out.safe.length} safe (${fmt(out.safe_fraction, 3)}, plain Monte Carlo; simulated in ${fmt(out.timing.simulate_s, 3)} s)`;
}

async function reachSet() {
  busy(true);
  showError(null);
  state.reach = null;
  try {
    const [dx, dy] = state.dims;
    if (dx === dy) throw new Error("pick two different coordinates for the reach set");
    const body = {...problemFields(state.request), kind: "reach_set", method: $("reach-method").value,
                  threshold: Number($("threshold").value), directions: 24};
    const fixed = x0().map((_, i) => i).filter((i) => i !== dx && i !== dy);
    if (fixed.length) body.slice = {E: fixed.map((i) => x0().map((_, j) => (j === i ? 1 : 0))), f: fixed.map((i) => x0()[i])};
    const res = await runJob(body, "reach set");
    const pts = res.vertices.map((v) => [v.x0[dx], v.x0[dy]]);
    state.reach = {polygon: hull(pts)};
    $("reach-info").textContent = `${res.status}: ${res.vertices.length} certified vertices, area ${fmt(res.volume, 4)}, ` +
                                  `confidence ${res.confidence} (${fmt(res.timing.total_s, 2)} s)`;
    showProgress(null);
  } catch (err) {
    showProgress(null);
    showError(err);
  } finally {
    draw();
    busy(false);
  }
}

function hull(pts) {   // Andrew's monotone chain
  const p = [...pts].sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  if (p.length < 3) return p;
  const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  const half = (list) => {
    const out = [];
    for (const q of list) {
      while (out.length >= 2 && cross(out[out.length - 2], out[out.length - 1], q) <= 0) out.pop();
      out.push(q);
    }
    out.pop();
    return out;
  };
  return [...half(p), ...half([...p].reverse())];
}

// --- wiring --------------------------------------------------------------------------------------

function loadExample(name) {
  const req = state.examples[name];
  if (!req) throw new Error(`no example ${JSON.stringify(name)} (have: ${Object.keys(state.examples).join(", ")})`);
  $("example").value = name;
  setRequest(structuredClone(req));
}

async function start() {
  const params = new URLSearchParams(location.search);
  try {
    const [spec, examples] = await Promise.all([api("GET", "/openapi.json"), api("GET", "/playground/examples")]);
    const methods = spec.components.schemas.UnderapproxRequest.properties.method.enum;   // the API's own lists
    const reachMethods = spec.components.schemas.ReachSetRequest.properties.method.enum;
    $("reach-method").replaceChildren(...reachMethods.map((m) => new Option(m, m)));
    $("method").replaceChildren(...methods.map((m) => new Option(m, m)));
    state.examples = examples.examples;
    $("example").replaceChildren(...Object.keys(state.examples).map((k) => new Option(k.replace(/_/g, " "), k)));
    loadExample(params.get("example") || Object.keys(state.examples)[0]);
    if (params.get("method")) $("method").value = params.get("method");
  } catch (err) {
    showError(err);
    document.body.dataset.state = "error";
    return;
  }
  $("example").addEventListener("change", () => loadExample($("example").value));
  $("apply").addEventListener("click", () => {
    try { setRequest(JSON.parse($("request").value)); } catch (err) { showError(err); }
  });
  for (const [id, k] of [["dim-x", 0], ["dim-y", 1]]) {
    $(id).addEventListener("change", async () => {
      state.dims[k] = Number($(id).value);
      state.reach = null;
      try { await sampleRuns(); } catch (err) { showError(err); }
      draw();
    });
  }
  $("plot").addEventListener("click", (ev) => {
    if (!state.view) return;
    const rect = ev.target.getBoundingClientRect();
    const scale = ev.target.width / rect.width;
    const [a, b] = state.view.t.world((ev.clientX - rect.left) * scale, (ev.clientY - rect.top) * scale);
    const [dx, dy] = state.dims;
    state.request.x0[dx] = Number(a.toPrecision(4));
    if (dy !== dx) state.request.x0[dy] = Number(b.toPrecision(4));
    const reach = state.reach;
    clearResults();
    state.reach = reach;
    writeRequest();
    draw();
  });
  $("access").addEventListener("submit", (ev) => ev.preventDefault());
  $("cancel").addEventListener("click", () => {
    if (state.job) api("DELETE", `/v1/jobs/${state.job}`).catch(showError);
  });
  $("run").addEventListener("click", run);
  $("reach").addEventListener("click", reachSet);
  document.body.dataset.state = "ready";
  if (params.get("run") === "1") await run();
}

document.addEventListener("DOMContentLoaded", start);
