"""The live page: a Leaflet map (served by the fleet server itself, no CDN) over tiles from
the operator's tile server (`fleet.tile_url`), and the status board.

Each vehicle is an arrow rotated by its estimated heading, with a thin line along its GPS
course, its track of the last `fleet.trail_s` (from the query API) and a label that is hidden
while it would overprint another one; the table beside the map shows heading, sigma, speed,
GPS and magnetometer state, the gateway's link (its retained MQTT status: online, or offline
by its last will) and how long ago the server received the vehicle's newest record (not its
record time, which a gateway's clock sets). A vehicle's name (in the table, or a click on
its arrow) opens its page (fleet/vehicle_page.py). Each vehicle's newest driving events
(`EVENTS_SHOWN`, from /api/v1/vehicles/<id>/events, fleet/events.py) are diamonds on the map
where they happened, coloured by kind, with kind, peak g and time in their tooltip; they are
fetched with the trail. Updates arrive as server-sent events from /api/v1/stream. The page
carries a Content-Security-Policy: its one inline script runs by nonce, images come from the
server and the tile server only, connections go to the server.
"""

import html
import json
import secrets

from gyrogate.fleet.settings import FleetSettings, tile_origin

LOGOUT_FORM = """<form method="post" action="/logout"><input type="hidden" name="csrf"
value="{csrf}"><button id="logout" type="submit">sign out</button></form>"""


def content_security_policy(settings: FleetSettings, nonce: str) -> str:
    tiles = tile_origin(settings.tile_url)
    return (
        "default-src 'none'; "
        f"script-src 'self' 'nonce-{nonce}'; "
        "style-src 'self' 'unsafe-inline'; "
        f"img-src 'self' data: {tiles}; "
        "connect-src 'self'; "
        "form-action 'self'; frame-ancestors 'none'; base-uri 'none'"
    )


def live_page(operator: str, csrf: str, settings: FleetSettings | None = None) -> tuple[str, str]:
    """(page, Content-Security-Policy) for a signed-in operator; with a sign-out form when a
    session holds `csrf`."""
    settings = settings or FleetSettings()
    nonce = secrets.token_urlsafe(18)
    logout = LOGOUT_FORM.replace("{csrf}", html.escape(csrf)) if csrf else ""
    config = json.dumps(
        {
            "tile_url": settings.tile_url,
            "attribution": settings.tile_attribution,
            "trail_s": settings.trail_s,
        }
    ).replace("<", "\\u003c")
    page = (
        LIVE_PAGE.replace("{operator}", html.escape(operator))
        .replace("{logout}", logout)
        .replace("{nonce}", nonce)
        .replace("{config}", config)
    )
    return page, content_security_policy(settings, nonce)


LIVE_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>gyrogate fleet - live</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<link rel="stylesheet" href="/static/leaflet/leaflet.css">
<style>
 body{margin:0;font:14px system-ui,sans-serif;background:#10151c;color:#dde3ea;display:flex;
      flex-direction:column;height:100vh}
 header{padding:8px 14px;background:#18202a;display:flex;gap:18px;align-items:baseline}
 header h1{font-size:16px;margin:0} #conn{font-size:12px} .ok{color:#5fd38d} .bad{color:#ff6b6b}
 main{flex:1;display:flex;min-height:0}
 #map{flex:1;min-width:0;background:#0b1016}
 #side{width:560px;overflow:auto;border-left:1px solid #26313d}
 table{border-collapse:collapse;width:100%;font-variant-numeric:tabular-nums}
 th,td{padding:4px 8px;border-bottom:1px solid #26313d;text-align:right;white-space:nowrap}
 th:first-child,td:first-child{text-align:left} th{background:#18202a;position:sticky;top:0}
 .stale td{color:#7d8894} td a{color:inherit} header form{margin:0} #operator{margin-left:auto}
 .vehicle{width:40px;height:40px} .vehicle svg{overflow:visible}
 .leaflet-tooltip.label{padding:1px 5px;font:12px system-ui,sans-serif;line-height:1.3}
 .leaflet-tooltip.label.hidden{visibility:hidden}
 .leaflet-container .leaflet-control-attribution{font-size:11px}
 .event{width:16px;height:16px} .event svg{display:block}
 .leaflet-tooltip.event-tip{padding:1px 5px;font:12px system-ui,sans-serif}
</style></head>
<body>
<header><h1>gyrogate fleet</h1><span id="count">0 vehicles</span>
<span id="conn" class="bad">connecting...</span><button id="fit" type="button">fit all</button>
<span id="operator">{operator}</span>{logout}</header>
<main>
<div id="map" role="region" aria-label="map of vehicle positions and headings"></div>
<div id="side"><table><thead><tr><th>vehicle</th><th>heading</th><th>&sigma;</th>
<th>speed km/h</th><th>GPS</th><th>mag</th><th>link</th><th>last seen</th></tr></thead>
<tbody id="rows"></tbody></table></div>
</main>
<script type="application/json" id="config">{config}</script>
<script src="/static/leaflet/leaflet.js"></script>
<script nonce="{nonce}">
"use strict";
const CONFIG = JSON.parse(document.getElementById("config").textContent);
const STALE_S = 30;
const states = new Map();
const links = new Map();  // vehicle -> online (the gateway's retained status)
const markers = new Map();  // vehicle -> {marker, heading, course, trail, points}
const eventMarks = new Map();  // vehicle -> the Leaflet markers of its driving events
const EVENTS_SHOWN = 20;  // newest events per vehicle on the map
const EVENT_COLORS = {braking: "#ff6b6b", acceleration: "#5fd38d", cornering: "#f5c04a",
  impact: "#ff3bd4"};
let skew = 0;  // server clock - browser clock, s
let fitted = false;
const SVG = "http://www.w3.org/2000/svg";
const map = L.map("map", {zoomControl: true, worldCopyJump: true}).setView([20, 0], 2);
L.tileLayer(CONFIG.tile_url, {maxZoom: 19, attribution: ""}).addTo(map);
map.attributionControl.setPrefix(false);
// Plain text: the attribution setting is no HTML.
const attribution = document.createElement("span");
attribution.textContent = CONFIG.attribution;
map.attributionControl.addAttribution(attribution.outerHTML);
function svgEl(name, attrs, parent) {
  const e = document.createElementNS(SVG, name);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (parent) parent.appendChild(e);
  return e;
}
function fmt(x, d) { return x === null || x === undefined ? "-" : x.toFixed(d); }
function now() { return Date.now() / 1000 + skew; }
// Age from the server's receipt of the newest record (ingested_at), not its record time.
function ageS(s) { return now() - Date.parse(s.ingested_at || s.t) / 1000; }
function age(s) {
  const a = ageS(s);
  if (a < 60) return Math.max(0, a).toFixed(0) + " s";
  if (a < 3600) return (a / 60).toFixed(0) + " min";
  return (a / 3600).toFixed(1) + " h";
}
function color(s) { return !s.gps_ok ? "#ff3b3b" : (!s.mag_ok ? "#f5a623" : "#1fbf60"); }
function makeMarker(s) {
  const box = document.createElement("div");
  box.className = "vehicle"; box.dataset.vehicle = s.vehicle;
  const svg = svgEl("svg", {width: 40, height: 40, viewBox: "-20 -20 40 40"}, box);
  const course = svgEl("line", {x1: 0, y1: 0, x2: 0, y2: -26, stroke: "#1a3fb0",
    "stroke-width": 2, class: "course"}, svg);
  const heading = svgEl("path", {d: "M0,-15 L9,10 L0,5 L-9,10 Z", stroke: "#0b1016",
    "stroke-width": 1.5, class: "heading"}, svg);
  const dot = svgEl("circle", {r: 6, stroke: "#0b1016", "stroke-width": 1.5, class: "dot"}, svg);
  const icon = L.divIcon({html: box, className: "", iconSize: [40, 40], iconAnchor: [20, 20]});
  const marker = L.marker([s.lat, s.lon], {icon: icon, keyboard: false}).addTo(map);
  marker.on("click", () => { location.href = "/vehicle/" + encodeURIComponent(s.vehicle); });
  const label = document.createElement("span");  // text, never parsed as HTML
  label.textContent = s.vehicle;
  marker.bindTooltip(label, {permanent: true, direction: "right", offset: [16, 0],
    className: "label"});
  const trail = L.polyline([], {color: "#1a5cff", weight: 3, opacity: 0.75,
    interactive: false}).addTo(map);
  return {marker, box, heading, course, dot, label, trail, points: [], fetched: 0};
}
function updateMarker(s) {
  let m = markers.get(s.vehicle);
  if (!m) { m = makeMarker(s); markers.set(s.vehicle, m); }
  m.marker.setLatLng([s.lat, s.lon]);
  const dir = s.heading_deg !== null ? s.heading_deg : s.cog_deg;
  const c = color(s);
  m.heading.style.display = dir === null ? "none" : "";
  m.dot.style.display = dir === null ? "" : "none";
  m.heading.setAttribute("fill", c); m.dot.setAttribute("fill", c);
  if (dir !== null) m.heading.style.transform = "rotate(" + dir.toFixed(1) + "deg)";
  m.course.style.display = s.cog_deg === null || !s.gps_ok ? "none" : "";
  if (s.cog_deg !== null) m.course.style.transform = "rotate(" + s.cog_deg.toFixed(1) + "deg)";
  m.box.style.opacity = ageS(s) > STALE_S ? "0.5" : "1";
  const speed = s.speed_mps === null ? "" : " " + fmt(s.speed_mps * 3.6, 0) + " km/h";
  if (m.label.textContent !== s.vehicle + speed) m.label.textContent = s.vehicle + speed;
}
function addPoint(m, s) {
  const last = m.points[m.points.length - 1];
  if (last && last.t >= Date.parse(s.t)) return;
  m.points.push({t: Date.parse(s.t), ll: [s.lat, s.lon]});
  trimTrail(m);
}
function trimTrail(m) {
  const first = Date.parse(states.get(m.box.dataset.vehicle).t) - CONFIG.trail_s * 1000;
  while (m.points.length && m.points[0].t < first) m.points.shift();
  m.trail.setLatLngs(m.points.map(p => p.ll));
}
async function fetchTrail(vehicle) {
  const m = markers.get(vehicle), s = states.get(vehicle);
  if (!m || !s || CONFIG.trail_s <= 0) return;
  m.fetched = now();
  const start = Date.parse(s.t) / 1000 - CONFIG.trail_s;
  const url = "/api/v1/vehicles/" + encodeURIComponent(vehicle) + "/track?start=" +
    start.toFixed(3) + "&limit=5000";
  try {
    const r = await fetch(url, {credentials: "same-origin"});
    if (!r.ok) return;
    const rows = await r.json();
    const pts = rows.filter(p => p.lat !== null && p.lon !== null)
      .map(p => ({t: Date.parse(p.t), ll: [p.lat, p.lon]}));
    const lastFetched = pts.length ? pts[pts.length - 1].t : -Infinity;
    m.points = pts.concat(m.points.filter(p => p.t > lastFetched));
    trimTrail(m);
  } catch (e) { /* the next round tries again */ }
}
function eventText(e) {
  const peak = e.peak_g === null ? "-" : e.peak_g.toFixed(2) + " g";
  return e.kind + ", peak " + peak + ", " + new Date(e.t_unix_s * 1000).toISOString();
}
// One diamond per event with a position, where it happened; the text is never HTML.
function drawEvents(vehicle, events) {
  for (const mk of eventMarks.get(vehicle) || []) mk.remove();
  const placed = events.filter(e => e.lat_deg !== null && e.lon_deg !== null);
  eventMarks.set(vehicle, placed.map(e => {
    const text = vehicle + ": " + eventText(e);
    const box = document.createElement("div");
    box.className = "event"; box.title = text; box.setAttribute("aria-label", text);
    Object.assign(box.dataset, {vehicle: vehicle, kind: e.kind, peakG: e.peak_g,
      t: e.t_unix_s});
    const svg = svgEl("svg", {width: 16, height: 16, viewBox: "-8 -8 16 16"}, box);
    svgEl("path", {d: "M0,-7 L7,0 L0,7 L-7,0 Z", fill: EVENT_COLORS[e.kind] || "#dde3ea",
      stroke: "#0b1016", "stroke-width": 1.5}, svg);
    const icon = L.divIcon({html: box, className: "", iconSize: [16, 16], iconAnchor: [8, 8]});
    const mk = L.marker([e.lat_deg, e.lon_deg], {icon: icon, keyboard: false,
      zIndexOffset: -1000}).addTo(map);  // under the vehicles' arrows
    const tip = document.createElement("span");
    tip.textContent = text;
    mk.bindTooltip(tip, {direction: "top", offset: [0, -8], className: "event-tip"});
    return mk;
  }));
}
async function fetchEvents(vehicle) {
  const url = "/api/v1/vehicles/" + encodeURIComponent(vehicle) + "/events?limit=" +
    EVENTS_SHOWN;
  try {
    const r = await fetch(url, {credentials: "same-origin"});
    if (r.ok) drawEvents(vehicle, await r.json());
  } catch (e) { /* the next round tries again */ }
}
// Each trail is fetched again once a minute, only while its vehicle is on or near the view
// (live records extend it in between): a large fleet costs what the operator looks at.
async function refreshTrails() {
  const near = map.getBounds().pad(0.5);
  for (const v of [...markers.keys()]) {
    const m = markers.get(v);
    if (now() - m.fetched >= 60 && near.contains(m.marker.getLatLng())) {
      await fetchTrail(v);
      await fetchEvents(v);
    }
  }
}
// Labels: a label that would overprint one already shown is hidden (the table lists all).
function declutter() {
  const shown = [];
  const sorted = [...markers.entries()].sort((a, b) => a[0] < b[0] ? -1 : 1);
  for (const [, m] of sorted) {
    const tip = m.marker.getTooltip() && m.marker.getTooltip().getElement();
    if (!tip) continue;
    tip.classList.remove("hidden");
    const r = tip.getBoundingClientRect();
    const hit = shown.some(o => r.left < o.right && o.left < r.right &&
      r.top < o.bottom && o.top < r.bottom);
    if (hit) tip.classList.add("hidden"); else shown.push(r);
  }
}
function fitAll() {
  const placed = [...states.values()].filter(s => s.lat !== null && s.lon !== null);
  if (!placed.length) return false;
  const b = L.latLngBounds(placed.map(s => [s.lat, s.lon]));
  map.fitBounds(b.pad(0.3), {maxZoom: 16, animate: false});
  return true;
}
document.getElementById("fit").addEventListener("click", fitAll);
map.on("zoomend moveend", declutter);
function draw() {
  for (const s of states.values()) {
    if (s.lat === null || s.lon === null) continue;
    updateMarker(s);
  }
  if (!fitted) fitted = fitAll();
  declutter();
  const rows = document.getElementById("rows");
  const sorted = [...states.values()].sort((a, b) => a.vehicle < b.vehicle ? -1 : 1);
  rows.replaceChildren(...sorted.map(s => {
    const tr = document.createElement("tr");
    tr.dataset.vehicle = s.vehicle; tr.dataset.seq = s.seq;
    if (ageS(s) > STALE_S) tr.className = "stale";
    const cells = [s.vehicle, fmt(s.heading_deg, 1) + "\\u00b0", fmt(s.heading_sigma_deg, 1),
      fmt(s.speed_mps === null ? null : s.speed_mps * 3.6, 1),
      s.gps_ok ? "ok" : "no fix", s.mag_ok ? "ok" : "rejected",
      !links.has(s.vehicle) ? "-" : (links.get(s.vehicle) ? "online" : "offline"), age(s)];
    cells.forEach((c, i) => {
      const td = document.createElement("td");
      if (i === 0) {
        const a = document.createElement("a"); a.textContent = c;
        a.href = "/vehicle/" + encodeURIComponent(s.vehicle); td.appendChild(a);
      } else td.textContent = c;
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
  if (!old || Date.parse(s.t) >= Date.parse(old.t)) {
    states.set(s.vehicle, s);
    if (s.lat !== null && s.lon !== null) {
      const known = markers.has(s.vehicle);
      updateMarker(s);
      addPoint(markers.get(s.vehicle), s);
      if (!known) { fetchTrail(s.vehicle); fetchEvents(s.vehicle); }
    }
  }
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
setInterval(draw, 1000);
setInterval(refreshTrails, 5000);
</script>
</body></html>
"""
