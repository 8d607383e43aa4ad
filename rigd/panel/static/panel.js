// rigd panel: the scope (uPlot, fed by the daemon's stream over the websocket), the state line and
// the controls (each a POST with the token; the panel's server sends it to the daemon's socket).
"use strict";

const COLS = ["tick", "t_s", "setpoint_mm", "position_mm", "valve_v", "pressure_a_kpa",
              "pressure_b_kpa", "state", "controller", "lateness_s"];
const C = Object.fromEntries(COLS.map((c, i) => [c, i]));
const MAX_KEEP_S = 130; // the longest window a user may choose, and a little more
const STATES = ["idle", "active", "fault"];

const stats = { samples: 0, frames: 0, messages: 0, lastT: null, dropped: 0, source: null };
window.panelStats = stats; // read by the browser test

const $ = (id) => document.getElementById(id);
let token = sessionStorage.getItem("rigd-token") || "";
function readFragment() {
  // The URL of rigd panel --print-url carries the token after '#': never sent to the server.
  const frag = new URLSearchParams(location.hash.slice(1));
  if (!frag.get("token")) return false;
  token = frag.get("token");
  sessionStorage.setItem("rigd-token", token);
  history.replaceState(null, "", location.pathname); // the token does not stay in the address bar
  $("token").value = token;
  return true;
}
readFragment();
$("token").value = token;
window.addEventListener("hashchange", () => { if (readFragment()) checkToken(); });

// -- the data: columns of the samples kept ------------------------------------------------------
const data = { t: [], sp: [], pos: [], valve: [], pa: [], pb: [] };
function push(row) {
  const t = row[C.t_s];
  if (t === null) return;
  const last = data.t.length ? data.t[data.t.length - 1] : -Infinity;
  if (t <= last) { if (t < last - 1) clear(); else return; } // a restart of the daemon's clock
  data.t.push(t);
  data.sp.push(row[C.setpoint_mm]);
  data.pos.push(row[C.position_mm]);
  data.valve.push(row[C.valve_v]);
  data.pa.push(row[C.pressure_a_kpa]);
  data.pb.push(row[C.pressure_b_kpa]);
  stats.samples++;
  stats.lastT = t;
  fresh = true;
}
function clear() { for (const k in data) data[k].length = 0; }
function trim() {
  if (!data.t.length) return;
  const cut = data.t[data.t.length - 1] - MAX_KEEP_S;
  let n = 0;
  while (n < data.t.length && data.t[n] < cut) n++;
  if (n > 1000 || (n > 0 && data.t.length > 200000)) for (const k in data) data[k].splice(0, n);
}

// -- the plots ------------------------------------------------------------------------------------
function size() { return { width: Math.max(300, $("scope").clientWidth - 10), height: 240 }; }
const common = {
  ...size(),
  cursor: { drag: { x: true, y: false } },
  scales: { x: { time: false } },
  legend: { live: false },
};
const posPlot = new uPlot({
  ...common,
  title: "position",
  series: [
    { label: "t s" },
    { label: "setpoint mm", stroke: "#888", dash: [6, 4], scale: "mm" },
    { label: "position mm", stroke: "#1565c0", width: 2, scale: "mm" },
    { label: "valve V", stroke: "#c62828", scale: "V" },
  ],
  axes: [{}, { scale: "mm", label: "mm" }, { scale: "V", side: 1, label: "V", grid: { show: false } }],
}, [[], [], [], []], $("plot-pos"));
const pPlot = new uPlot({
  ...common,
  title: "chamber pressures",
  series: [
    { label: "t s" },
    { label: "A kPa", stroke: "#2e7d32" },
    { label: "B kPa", stroke: "#6a1b9a" },
  ],
  axes: [{}, { label: "kPa" }],
}, [[], [], []], $("plot-p"));
window.addEventListener("resize", () => { posPlot.setSize(size()); pPlot.setSize(size()); });

let paused = false;
let shown = null; // [i0, i1) of data shown: what "save this window" saves
function windowS() { const w = parseFloat($("window").value); return w > 0 ? Math.min(w, 120) : 10; }
function slice() {
  const n = data.t.length;
  if (!n) return [0, 0];
  const from = data.t[n - 1] - windowS();
  let lo = 0, hi = n - 1;
  while (lo < hi) { const mid = (lo + hi) >> 1; if (data.t[mid] < from) lo = mid + 1; else hi = mid; }
  return [lo, n];
}
// 30 frames a second at most, and only when samples came: enough for a scope (the issue asks
// 20), and half the browser's drawing of a 60 Hz display for the same picture.
const FRAME_MS = 1000 / 30;
let lastDraw = 0, fresh = false;
function draw(now) {
  requestAnimationFrame(draw);
  if (paused || !fresh || now - lastDraw < FRAME_MS - 2) return;
  lastDraw = now;
  fresh = false;
  const [a, b] = slice();
  shown = [a, b];
  const t = data.t.slice(a, b);
  posPlot.setData([t, data.sp.slice(a, b), data.pos.slice(a, b), data.valve.slice(a, b)]);
  pPlot.setData([t, data.pa.slice(a, b), data.pb.slice(a, b)]);
  stats.frames++;
}
requestAnimationFrame(draw);
$("pause").onclick = () => {
  paused = !paused;
  $("pause").textContent = paused ? "resume" : "pause";
};

// -- save this window -----------------------------------------------------------------------------
function visibleRange() {
  // What is on screen: the plot's x scale (zoomed or not) within the samples drawn.
  const [a, b] = shown || slice();
  const x0 = posPlot.scales.x.min, x1 = posPlot.scales.x.max;
  let i0 = a, i1 = b;
  while (i0 < b && data.t[i0] < x0) i0++;
  while (i1 > i0 && data.t[i1 - 1] > x1) i1--;
  return [i0, i1];
}
function download(name, href) {
  const link = document.createElement("a");
  link.download = name; link.href = href; link.click();
}
function stamp() { return new Date().toISOString().replace(/[:.]/g, "-"); }
$("save-csv").onclick = () => {
  const [i0, i1] = visibleRange();
  const lines = ["t_s,setpoint_mm,position_mm,valve_v,pressure_a_kpa,pressure_b_kpa"];
  const f = (x) => (x === null || x === undefined ? "nan" : String(x));
  for (let i = i0; i < i1; i++) {
    lines.push([data.t[i], data.sp[i], data.pos[i], data.valve[i], data.pa[i], data.pb[i]].map(f).join(","));
  }
  const blob = new Blob([lines.join("\n") + "\n"], { type: "text/csv" });
  download(`rigd-scope-${stamp()}.csv`, URL.createObjectURL(blob));
};
$("save-png").onclick = () => {
  const canvases = [posPlot, pPlot].map((p) => p.root.querySelector("canvas"));
  const out = document.createElement("canvas");
  out.width = Math.max(...canvases.map((c) => c.width));
  out.height = canvases.reduce((h, c) => h + c.height, 0);
  const ctx = out.getContext("2d");
  ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, out.width, out.height);
  let y = 0;
  for (const c of canvases) { ctx.drawImage(c, 0, y); y += c.height; }
  download(`rigd-scope-${stamp()}.png`, out.toDataURL("image/png"));
};

// -- the state line -------------------------------------------------------------------------------
function pill(id, text, cls) { const el = $(id); el.textContent = text; el.className = "pill " + (cls || ""); }
function showStatus(doc) {
  const s = doc.status;
  const link = doc.link || {};
  const lk = $("link");
  if (!s || !link.stream) {
    lk.hidden = false;
    lk.textContent = doc.error || link.error || "no stream from the daemon yet";
  } else lk.hidden = true;
  if (!s) { pill("state", "unreachable", "bad"); return; }
  pill("state", s.state, s.state === "fault" ? "bad" : s.state === "active" ? "ok" : "");
  pill("controller", s.controller);
  const rec = s.recording || {};
  pill("recording", rec.recording ? "recording" : "not recording", rec.error ? "bad" : rec.recording ? "ok" : "");
  const t = s.timing || {};
  const late = t.lateness_s || {};
  const health = `overruns ${t.overruns ?? "?"}, missed ${t.missed_periods ?? "?"}` +
    (late.p99 !== undefined && late.p99 !== null ? `, late p99 ${(late.p99 * 1e6).toFixed(0)} µs` : "");
  pill("timing", health, (t.missed_periods || 0) > 0 ? "warn" : "");
  const f = $("fault");
  if (s.fault) { f.hidden = false; f.textContent = "FAULT: " + (s.fault.reason || JSON.stringify(s.fault)); }
  else f.hidden = true;
  if (doc.experiment) showExperiment(doc.experiment);
}
let lastFigure = null;
function showExperiment(e) {
  if (!e.kind) return;
  $("exp-state").textContent = e.running ? `${e.kind} running…` :
    e.error ? `${e.kind} failed: ${e.error}` : `${e.kind} done (exit ${e.exit_code})`;
  if (e.figure && !e.running && lastFigure !== e.args.join(" ")) {
    lastFigure = e.args.join(" ");
    $("exp-figure").src = e.figure + "?t=" + Date.now();
    $("exp-figure").hidden = false;
    $("exp-figure").onclick = () => window.open($("exp-figure").src, "_blank"); // full size
  }
}

// -- the websocket --------------------------------------------------------------------------------
function connect() {
  const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host +
                           location.pathname.replace(/\/$/, "") + "/ws");
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    stats.messages++;
    if (m.type === "rows") {
      for (const r of m.rows) push(r);
      stats.dropped = m.dropped; stats.source = m.source;
      trim();
    } else if (m.type === "status") showStatus(m);
    else if (m.type === "stream") $("rate").textContent = `${(m.rows_per_s || 0).toFixed(0)} samples/s per trace`;
    else if (m.type === "link") showStatus({ status: null, link: m });
  };
  ws.onclose = () => setTimeout(connect, 1000);
}
connect();

// -- the controls ---------------------------------------------------------------------------------
function access(ok) {
  pill("access", ok ? "control" : "read-only", ok ? "ok" : "");
  for (const b of document.querySelectorAll("#controls button")) b.disabled = !ok;
}
async function checkToken() {
  if (!token) { access(false); return; }
  const r = await fetch("api/token", { headers: { "X-Rigd-Token": token } });
  access(r.ok);
}
$("token").onchange = () => {
  token = $("token").value.trim();
  sessionStorage.setItem("rigd-token", token);
  checkToken();
};
checkToken();

async function post(url, body) {
  const r = await fetch(url, {
    method: "POST",
    headers: { "Content-Type": "application/json", "X-Rigd-Token": token },
    body: JSON.stringify(body),
  });
  let doc;
  try { doc = await r.json(); } catch (e) { doc = { ok: false, error: `HTTP ${r.status}` }; }
  $("reply").textContent = `${r.status} ${JSON.stringify(doc, null, 1)}`;
  return { status: r.status, doc };
}
window.panelCommand = (verb, args) => post("api/command", { verb, args: args || {} });
const COMMANDS = {
  switch: () => ["switch", { controller: $("ctl-name").value }],
  move: () => ["move", { mm: parseFloat($("move-mm").value) }],
  stop: () => ["stop", {}],
  reset: () => ["reset", {}],
  reload: () => ["reload", {}],
  "record-on": () => ["record", { on: true, label: "panel" }],
  "record-off": () => ["record", { on: false }],
};
for (const b of document.querySelectorAll("[data-cmd]")) {
  b.onclick = () => { const [verb, args] = COMMANDS[b.dataset.cmd](); window.panelCommand(verb, args); };
}
for (const b of document.querySelectorAll("[data-exp]")) {
  b.onclick = () => {
    const kind = b.dataset.exp;
    const body = kind === "step"
      ? { kind, mm: $("step-mm").value, from_mm: $("step-from").value, hold_s: $("step-hold").value }
      : { kind, amplitude_mm: $("sine-amp").value, freq_hz: $("sine-freq").value,
          cycles: parseInt($("sine-cycles").value, 10) };
    body.controller = $("exp-ctl").value;
    post("api/experiment", body);
  };
}
