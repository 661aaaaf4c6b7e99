"""The live page: one self-contained HTML document (inline SVG and JavaScript, no CDN, no tiles).

Vehicles are drawn on an equirectangular plot fitted to their positions, each as an arrow
pointing along its heading (course over ground when there is no heading), with its speed;
the table beside it shows heading, sigma, speed, GPS and magnetometer state, the gateway's
link (its retained MQTT status: online, or offline by its last will) and last seen.
Updates arrive as server-sent events from /api/v1/stream.
"""

import html

LOGOUT_FORM = """<form method="post" action="/logout"><input type="hidden" name="csrf"
value="{csrf}"><button id="logout" type="submit">sign out</button></form>"""


def live_page(operator: str, csrf: str) -> str:
    """The page for a signed-in operator; with a sign-out form when a session holds `csrf`."""
    logout = LOGOUT_FORM.replace("{csrf}", html.escape(csrf)) if csrf else ""
    return LIVE_PAGE.replace("{operator}", html.escape(operator)).replace("{logout}", logout)


LIVE_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>gyrogate fleet - live</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
 body{margin:0;font:14px system-ui,sans-serif;background:#10151c;color:#dde3ea;display:flex;
      flex-direction:column;height:100vh}
 header{padding:8px 14px;background:#18202a;display:flex;gap:18px;align-items:baseline}
 header h1{font-size:16px;margin:0} #conn{font-size:12px} .ok{color:#5fd38d} .bad{color:#ff6b6b}
 main{flex:1;display:flex;min-height:0}
 #map{flex:1;min-width:0;background:#0b1016}
 #side{width:600px;overflow:auto;border-left:1px solid #26313d}
 table{border-collapse:collapse;width:100%;font-variant-numeric:tabular-nums}
 th,td{padding:4px 8px;border-bottom:1px solid #26313d;text-align:right;white-space:nowrap}
 th:first-child,td:first-child{text-align:left} th{background:#18202a;position:sticky;top:0}
 .stale td{color:#7d8894} text{fill:#dde3ea;font-size:11px}
 .grid{stroke:#1e2833;stroke-width:1} header form{margin:0}
</style></head>
<body>
<header><h1>gyrogate fleet</h1><span id="count">0 vehicles</span>
<span id="conn" class="bad">connecting...</span>
<span id="operator" style="margin-left:auto">{operator}</span>{logout}</header>
<main>
<svg id="map" role="img" aria-label="vehicle positions and headings"></svg>
<div id="side"><table><thead><tr><th>vehicle</th><th>heading</th><th>&sigma;</th>
<th>speed km/h</th><th>GPS</th><th>mag</th><th>link</th><th>last seen</th></tr></thead>
<tbody id="rows"></tbody></table></div>
</main>
<script>
"use strict";
const states = new Map();
const links = new Map();  // vehicle -> online (the gateway's retained status)
let skew = 0;  // server clock - browser clock, s
const svg = document.getElementById("map");
const NS = "http://www.w3.org/2000/svg";
function el(name, attrs, parent) {
  const e = document.createElementNS(NS, name);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (parent) parent.appendChild(e);
  return e;
}
function fmt(x, d) { return x === null || x === undefined ? "-" : x.toFixed(d); }
function age(s) {
  const a = Date.now() / 1000 + skew - Date.parse(s.t) / 1000;
  if (a < 60) return Math.max(0, a).toFixed(0) + " s";
  if (a < 3600) return (a / 60).toFixed(0) + " min";
  return (a / 3600).toFixed(1) + " h";
}
function draw() {
  const w = svg.clientWidth || 800, h = svg.clientHeight || 600;
  svg.setAttribute("viewBox", "0 0 " + w + " " + h);
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  const placed = [...states.values()].filter(s => s.lat !== null && s.lon !== null);
  let lat0 = 0, lat1 = 0, lon0 = 0, lon1 = 0;
  if (placed.length) {
    lat0 = Math.min(...placed.map(s => s.lat)); lat1 = Math.max(...placed.map(s => s.lat));
    lon0 = Math.min(...placed.map(s => s.lon)); lon1 = Math.max(...placed.map(s => s.lon));
  }
  const k = Math.cos((lat0 + lat1) / 2 * Math.PI / 180);
  const spanX = Math.max((lon1 - lon0) * k, 0.002), spanY = Math.max(lat1 - lat0, 0.002);
  const scale = Math.min((w - 120) / spanX, (h - 120) / spanY);
  const cx = (lon0 + lon1) / 2, cy = (lat0 + lat1) / 2;
  const px = lon => w / 2 + (lon - cx) * k * scale, py = lat => h / 2 - (lat - cy) * scale;
  for (let i = 1; i < 8; i++) {
    el("line", {x1: i * w / 8, y1: 0, x2: i * w / 8, y2: h, class: "grid"}, svg);
    el("line", {x1: 0, y1: i * h / 8, x2: w, y2: i * h / 8, class: "grid"}, svg);
  }
  el("text", {x: 10, y: h - 10}, svg).textContent = "N \\u2191  " +
    (spanY * 111.2).toFixed(2) + " km tall";
  for (const s of placed) {
    const dir = s.heading_deg !== null ? s.heading_deg : s.cog_deg;
    const g = el("g", {transform: "translate(" + px(s.lon).toFixed(1) + "," +
      py(s.lat).toFixed(1) + ")", "data-vehicle": s.vehicle}, svg);
    const color = !s.gps_ok ? "#ff6b6b" : (!s.mag_ok ? "#f5c04a" : "#5fd38d");
    if (dir !== null) {
      el("path", {d: "M0,-16 L9,10 L0,5 L-9,10 Z", fill: color, stroke: "#0b1016",
        transform: "rotate(" + dir.toFixed(1) + ")"}, g);
    } else {
      el("circle", {r: 7, fill: color}, g);
    }
    el("text", {x: 14, y: -4}, g).textContent = s.vehicle;
    el("text", {x: 14, y: 10}, g).textContent =
      fmt(s.speed_mps === null ? null : s.speed_mps * 3.6, 0) + " km/h";
  }
  const rows = document.getElementById("rows");
  const sorted = [...states.values()].sort((a, b) => a.vehicle < b.vehicle ? -1 : 1);
  rows.replaceChildren(...sorted.map(s => {
    const tr = document.createElement("tr");
    tr.dataset.vehicle = s.vehicle; tr.dataset.seq = s.seq;
    const stale = Date.now() / 1000 + skew - Date.parse(s.t) / 1000 > 30;
    if (stale) tr.className = "stale";
    const cells = [s.vehicle, fmt(s.heading_deg, 1) + "\\u00b0", fmt(s.heading_sigma_deg, 1),
      fmt(s.speed_mps === null ? null : s.speed_mps * 3.6, 1),
      s.gps_ok ? "ok" : "no fix", s.mag_ok ? "ok" : "rejected",
      !links.has(s.vehicle) ? "-" : (links.get(s.vehicle) ? "online" : "offline"), age(s)];
    cells.forEach((c, i) => {
      const td = document.createElement("td"); td.textContent = c;
      if (i === 4) td.className = s.gps_ok ? "ok" : "bad";
      if (i === 5) td.className = s.mag_ok ? "ok" : "bad";
      if (i === 6 && links.has(s.vehicle)) td.className = links.get(s.vehicle) ? "ok" : "bad";
      tr.appendChild(td);
    });
    return tr;
  }));
  document.getElementById("count").textContent = states.size + " vehicles";
}
function put(s) {
  const old = states.get(s.vehicle);
  if (!old || Date.parse(s.t) >= Date.parse(old.t)) states.set(s.vehicle, s);
}
const es = new EventSource("/api/v1/stream");
const conn = document.getElementById("conn");
es.addEventListener("snapshot", e => {
  const d = JSON.parse(e.data); skew = d.server_time - Date.now() / 1000;
  d.states.forEach(put); d.statuses.forEach(l => links.set(l.vehicle, l.online));
  draw(); conn.textContent = "live"; conn.className = "ok";
});
es.addEventListener("state", e => { put(JSON.parse(e.data)); draw(); });
es.addEventListener("status", e => {
  const l = JSON.parse(e.data); links.set(l.vehicle, l.online); draw();
});
es.addEventListener("heartbeat", e => {
  skew = JSON.parse(e.data).server_time - Date.now() / 1000;
});
es.onerror = () => { conn.textContent = "reconnecting..."; conn.className = "bad"; };
window.addEventListener("resize", draw);
setInterval(draw, 1000);
</script>
</body></html>
"""
