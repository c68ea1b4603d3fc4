// The companion's page: live state over server-sent events (api/stream), the path against the
// reference on a canvas, Release, and the mission (with web.token). Relative URLs only, so it
// works under BlueOS's /extensionv2/<name>/ proxy. No build step, no library.
"use strict";

const $ = (id) => document.getElementById(id);
const KEEP = 600;                       // path samples kept, as the companion keeps them
let path = [];                          // [x, y, z, xr, yr, zr]
let pathN = 0;                          // samples the companion had appended when path was last complete
let plan = [];
let planId = -1;
let lastMessage = 0;
let fetching = false;

function fmt(v, nd = 2, unit = "") {
  return v === null || v === undefined ? "-" : `${Number(v).toFixed(nd)}${unit}`;
}
function vec(a, nd = 2) {
  return a ? "[" + a.map((v) => fmt(v, nd)).join(", ") + "]" : "-";
}

async function loadPath() {
  if (fetching) return;
  fetching = true;
  try {
    const r = await fetch("api/path", { cache: "no-store" });
    if (r.ok) {
      const d = await r.json();
      path = d.path; pathN = d.path_n; plan = d.plan; planId = d.plan_id;
      draw();
    }
  } catch (e) { /* the stream's state shows the link */ }
  fetching = false;
}

function mergeTail(d) {
  if (d.plan_id !== planId) { loadPath(); return; }
  const tail = d.path_tail || [];
  const first = d.path_n - tail.length;           // index of tail[0]
  if (first > pathN) { loadPath(); return; }      // missed samples: read them all again
  for (let i = Math.max(0, pathN - first); i < tail.length; i++) path.push(tail[i]);
  pathN = Math.max(pathN, d.path_n);
  if (path.length > KEEP) path = path.slice(path.length - KEEP);
}

function bars(pwm) {
  const box = $("pwm");
  if (!pwm) { box.textContent = "no output yet"; return; }
  if (box.children.length !== pwm.length) {
    box.textContent = "";
    pwm.forEach((_, i) => {
      const row = document.createElement("div");
      row.className = "bar";
      row.innerHTML = `<span>T${i + 1}</span><span class="track"><span class="mid"></span>` +
        `<span class="fill"></span></span><span class="val"></span>`;
      box.appendChild(row);
    });
  }
  pwm.forEach((v, i) => {
    const row = box.children[i];
    const f = Math.max(-1, Math.min(1, (v - 1500) / 400));     // 1100..1900 us
    const fill = row.querySelector(".fill");
    fill.style.left = `${50 + Math.min(0, f) * 50}%`;
    fill.style.width = `${Math.abs(f) * 50}%`;
    row.querySelector(".val").textContent = v;
    row.dataset.pwm = v;
  });
}

function releases(list) {
  const ol = $("releases");
  ol.textContent = "";
  if (!list.length) { ol.innerHTML = '<li class="none">none</li>'; return; }
  list.slice().reverse().forEach((e) => {
    const li = document.createElement("li");
    li.textContent = `${new Date(e.wall * 1000).toLocaleTimeString()}: ${e.cause}`;
    ol.appendChild(li);
  });
}

function show(d) {
  const sup = $("supervisor");
  sup.textContent = d.supervisor;
  sup.className = "mode " + d.supervisor;
  $("reason").textContent = d.reason ? `(${d.reason})` : "";
  $("vehicle-mode").textContent = d.vehicle_mode || "no heartbeat";
  $("armed").textContent = d.armed ? "armed" : "disarmed";
  $("position").textContent = d.position ? vec(d.position) + " m" : "no position";
  $("reference").textContent = d.reference ? vec(d.reference) + " m" : "-";
  $("error").textContent = fmt(d.error_m, 3, " m");
  $("error-kind").textContent = d.error_m === null ? "" :
    `${d.error_kind}: the companion's ${d.error_source} against the reference`;
  $("sigma").textContent = vec(d.sigma_hat, 1);
  $("tick").textContent = fmt(d.tick_ms, 2, " ms");
  $("solve").textContent = fmt(d.solve_ms, 2, " ms");
  $("rtt").textContent = fmt(d.rtt_ms, 0, " ms");
  $("age").textContent = fmt(d.telemetry_age_ms, 0, " ms");
  $("dead").textContent = d.dead_thrusters.length ? d.dead_thrusters.join(", ") : "none";
  $("refused").textContent = d.refused || "-";
  $("preflight-refused").textContent = d.preflight_refused || "-";
  bars(d.pwm);
  releases(d.releases);
  const sel = $("trajectory");
  if (!sel.dataset.touched && d.mission) sel.value = d.mission.trajectory;
}

function draw() {
  const c = $("plot");
  const g = c.getContext("2d");
  const W = c.width, H = c.height, pad = 24;
  g.clearRect(0, 0, W, H);
  // top view: east (y) to the right, north (x) up
  // the view fits the path and its reference (the plan, which may run far ahead, is clipped);
  // before there is a path, it fits the plan
  const pts = [];
  path.forEach((p) => { pts.push([p[1], p[0]]); if (p[4] !== null) pts.push([p[4], p[3]]); });
  if (pts.length < 4) plan.forEach((p) => pts.push([p[1], p[0]]));
  c.dataset.points = path.length;
  c.dataset.draws = Number(c.dataset.draws) + 1;
  if (!pts.length) {
    g.fillStyle = "#8aa0b5"; g.font = "13px sans-serif";
    g.fillText("no position yet", pad, H / 2);
    return;
  }
  let [x0, x1, y0, y1] = [Infinity, -Infinity, Infinity, -Infinity];
  pts.forEach(([e, n]) => { x0 = Math.min(x0, e); x1 = Math.max(x1, e); y0 = Math.min(y0, n); y1 = Math.max(y1, n); });
  const span = Math.max(x1 - x0, y1 - y0, 1.0);
  const s = Math.min(W - 2 * pad, H - 2 * pad) / span;
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const X = (e) => W / 2 + (e - cx) * s, Y = (n) => H / 2 - (n - cy) * s;
  function line(list, ie, in_, color, width, dash) {
    g.strokeStyle = color; g.lineWidth = width; g.setLineDash(dash || []);
    g.beginPath();
    let started = false;
    list.forEach((p) => {
      if (p[ie] === null || p[in_] === null) { started = false; return; }
      if (!started) { g.moveTo(X(p[ie]), Y(p[in_])); started = true; } else g.lineTo(X(p[ie]), Y(p[in_]));
    });
    g.stroke();
  }
  line(plan, 1, 0, "#56687a", 1.5, [4, 4]);
  line(path, 4, 3, "#f1c40f", 2);
  line(path, 1, 0, "#3498db", 2);
  const last = path[path.length - 1];
  if (last) { g.fillStyle = "#e0e6ed"; g.beginPath(); g.arc(X(last[1]), Y(last[0]), 4, 0, 2 * Math.PI); g.fill(); }
  // scale bar: the largest of 0.5/1/2/5/10/... m that fits in a third of the width
  const steps = [0.5, 1, 2, 5, 10, 20, 50, 100, 200];
  const m = steps.filter((v) => v * s < W / 3).pop() || 0.5;
  g.setLineDash([]); g.strokeStyle = "#8aa0b5"; g.lineWidth = 2;
  g.beginPath(); g.moveTo(pad, H - 10); g.lineTo(pad + m * s, H - 10); g.stroke();
  g.fillStyle = "#8aa0b5"; g.font = "12px sans-serif"; g.fillText(`${m} m`, pad + m * s + 6, H - 6);
  g.fillText("N", W - 16, 16);
  drawDepth();
}

function drawDepth() {
  // depth against time: the path's z and the reference's, the last KEEP samples (down is down)
  const c = $("depth");
  const g = c.getContext("2d");
  const W = c.width, H = c.height, pad = 18;
  g.clearRect(0, 0, W, H);
  const zs = [];
  path.forEach((p) => { if (p[2] !== null) zs.push(p[2]); if (p[5] !== null) zs.push(p[5]); });
  if (!zs.length) return;
  let z0 = Math.min(...zs), z1 = Math.max(...zs);
  if (z1 - z0 < 1) { const m = (z0 + z1) / 2; z0 = m - 0.5; z1 = m + 0.5; }
  const X = (i) => pad + (i / Math.max(1, KEEP - 1)) * (W - 2 * pad);
  const Y = (z) => pad + (z - z0) / (z1 - z0) * (H - 2 * pad);
  [[5, "#f1c40f"], [2, "#3498db"]].forEach(([k, color]) => {
    g.strokeStyle = color; g.lineWidth = 2; g.beginPath();
    let started = false;
    path.forEach((p, i) => {
      if (p[k] === null) { started = false; return; }
      if (!started) { g.moveTo(X(i), Y(p[k])); started = true; } else g.lineTo(X(i), Y(p[k]));
    });
    g.stroke();
  });
  g.fillStyle = "#8aa0b5"; g.font = "12px sans-serif";
  g.fillText(`${z0.toFixed(1)} m`, 2, 12); g.fillText(`${z1.toFixed(1)} m`, 2, H - 4);
}

function connect() {
  const es = new EventSource("api/stream");
  es.addEventListener("state", (ev) => {
    const d = JSON.parse(ev.data);
    lastMessage = Date.now();
    $("link").textContent = "live"; $("link").className = "pill on";
    show(d);
    mergeTail(d);
    draw();
  });
  es.onerror = () => { $("link").textContent = "disconnected"; $("link").className = "pill off"; };
}

setInterval(() => {
  if (lastMessage && Date.now() - lastMessage > 2000) {
    $("link").textContent = "stale"; $("link").className = "pill off";
  }
}, 500);

$("release").addEventListener("click", async () => {
  const out = $("release-result");
  try {
    const r = await fetch("api/release", { method: "POST", headers: { "Content-Type": "application/json" }, body: "{}" });
    const d = await r.json();
    out.textContent = r.ok ? `Release: ${d.detail}` : `Release refused (${r.status}): ${d.detail}`;
    out.className = "note " + (r.ok ? "good" : "bad");
  } catch (e) {
    out.textContent = `Release not sent: ${e}`; out.className = "note bad";
  }
});

$("trajectory").addEventListener("change", () => { $("trajectory").dataset.touched = "1"; });
$("mission-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const out = $("settings-result");
  const token = $("token").value;
  const headers = { "Content-Type": "application/json" };
  if (token) headers["Authorization"] = `Bearer ${token}`;
  try {
    const r = await fetch("api/mission", { method: "POST", headers, body: JSON.stringify({ trajectory: $("trajectory").value }) });
    const d = await r.json();
    out.textContent = r.ok ? `Mission: ${d.detail}` : `Refused (${r.status}): ${d.detail}`;
    out.className = "note " + (r.ok ? "good" : "bad");
    out.dataset.status = r.status;
  } catch (e) {
    out.textContent = `Not sent: ${e}`; out.className = "note bad";
  }
});

async function loadSettings() {
  try {
    const r = await fetch("api/settings", { cache: "no-store" });
    const d = await r.json();
    const sel = $("trajectory");
    sel.textContent = "";
    d.trajectories.forEach((t) => { const o = document.createElement("option"); o.value = o.textContent = t; sel.appendChild(o); });
    sel.value = d.settings["mission.trajectory"];
    if (!d.token_configured) $("settings-result").textContent = "web.token is not set: the mission cannot be changed from here";
  } catch (e) { /* retried by the next page load */ }
}

loadSettings();
loadPath();
draw();
connect();
