"""A vehicle's page (/vehicle/<id>): its heading and GPS course over the `fleet.trail_s` up to
its newest record (by the records' own times), the heading's 1-sigma as a band around it, its
speed and its GPS and magnetometer state, drawn as SVG by the page's own script from the query
API (/api/v1/vehicles/<id>/track and /latest). Its driving events (/events, fleet/events.py)
are marks on the heading chart at their times (a dashed line labelled with kind and peak g,
the time in its title) and a list below, newest first.

Like the live page it is one document with one inline script (run by nonce under the same
Content-Security-Policy) and needs an operator's session.
"""

import html
import json
import secrets
import time

from gyrogate.fleet.live import content_security_policy
from gyrogate.fleet.settings import FleetSettings


def vehicle_page(
    vehicle: str, operator: str, settings: FleetSettings, csrf: str = ""
) -> tuple[str, str]:
    """(page, Content-Security-Policy) of `vehicle` (an id VEHICLE_RE accepts); csrf: the
    session's token, for the live-tracking button (fleet.commands)."""
    nonce = secrets.token_urlsafe(18)
    config = json.dumps(
        {
            "vehicle": vehicle,
            "window_s": settings.trail_s or 600.0,
            "server_time": time.time(),
            "csrf": csrf,
        }
    ).replace("<", "\\u003c")
    page = (
        VEHICLE_PAGE.replace("{vehicle}", html.escape(vehicle))
        .replace("{operator}", html.escape(operator))
        .replace("{nonce}", nonce)
        .replace("{config}", config)
    )
    return page, content_security_policy(settings, nonce)


VEHICLE_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>gyrogate fleet - {vehicle}</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
 body{margin:0;font:14px system-ui,sans-serif;background:#10151c;color:#dde3ea}
 header{padding:8px 14px;background:#18202a;display:flex;gap:18px;align-items:baseline}
 header h1{font-size:16px;margin:0} a{color:#8cb4ff} #operator{margin-left:auto}
 #now{display:flex;gap:22px;padding:8px 14px;font-variant-numeric:tabular-nums}
 #now b{font-weight:600} .ok{color:#5fd38d} .bad{color:#ff6b6b}
 svg{display:block;width:calc(100% - 28px);margin:4px 14px}
 .axis line{stroke:#26313d} .axis text,.title{fill:#9aa6b2;font-size:11px}
 .heading{fill:none;stroke:#5fd38d;stroke-width:2} .band{fill:#5fd38d;fill-opacity:.25}
 .cog{fill:#8cb4ff} .speed{fill:none;stroke:#f5c04a;stroke-width:2}
 .state-ok{fill:#2e8b57} .state-bad{fill:#c0392b}
 .legend span{margin-right:14px} #empty{padding:8px 14px;color:#9aa6b2}
 .event line{stroke:#ff6b6b;stroke-width:1.5;stroke-dasharray:4 3}
 .event text{fill:#ff6b6b;font-size:11px}
 .dv-lon{fill:none;stroke:#ff6b6b;stroke-width:2} .dv-lat{fill:none;stroke:#8cb4ff;stroke-width:2}
 .dv-res{fill:none;stroke:#dde3ea;stroke-width:1.5;stroke-dasharray:4 3} #edr-text{padding:0 14px}
</style></head>
<body>
<header><h1>{vehicle}</h1><a id="back" href="/live">live map</a>
<span class="legend"><span class="ok">&#9644; heading &plusmn; &sigma;</span>
<span style="color:#8cb4ff">&#8226; GPS course</span>
<span style="color:#f5c04a">&#9644; speed</span></span>
<button id="live" type="button" title="every record, 1 a second, for 15 minutes (admin)">
live tracking 15 min</button><span id="live-state"></span>
<span id="operator">{operator}</span></header>
<div id="now"></div>
<div id="empty"></div>
<svg id="angles" height="260" role="img" aria-label="heading and GPS course"></svg>
<svg id="speed" height="120" role="img" aria-label="speed"></svg>
<svg id="states" height="60" role="img" aria-label="GPS fix and magnetometer state"></svg>
<ol id="events" aria-label="driving events, newest first"></ol>
<p id="edr-text"></p>
<svg id="edr" height="180" role="img"
 aria-label="delta-v of the newest crash window against the time from its trigger"></svg>
<script type="application/json" id="config">{config}</script>
<script nonce="{nonce}">
"use strict";
const CONFIG = JSON.parse(document.getElementById("config").textContent);
const skew = CONFIG.server_time - Date.now() / 1000;
const NS = "http://www.w3.org/2000/svg";
const PAD = {l: 44, r: 10, t: 16, b: 20};
function el(name, attrs, parent) {
  const e = document.createElementNS(NS, name);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (parent) parent.appendChild(e);
  return e;
}
function fmt(x, d) { return x === null || x === undefined ? "-" : x.toFixed(d); }
function frame(svg, y0, y1, ticks, title, t0, t1) {
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  const w = svg.clientWidth || 900, h = Number(svg.getAttribute("height"));
  svg.setAttribute("viewBox", "0 0 " + w + " " + h);
  const X = t => PAD.l + (t - t0) / (t1 - t0) * (w - PAD.l - PAD.r);
  const Y = v => h - PAD.b - (v - y0) / (y1 - y0) * (h - PAD.t - PAD.b);
  const axis = el("g", {class: "axis"}, svg);
  for (const v of ticks) {
    el("line", {x1: PAD.l, x2: w - PAD.r, y1: Y(v), y2: Y(v)}, axis);
    el("text", {x: PAD.l - 6, y: Y(v) + 4, "text-anchor": "end"}, axis).textContent = v;
  }
  const span = t1 - t0, step = span > 1800 ? 600 : (span > 600 ? 300 : 60);
  for (let t = Math.ceil(t0 / step) * step; t <= t1; t += step) {
    el("line", {x1: X(t), x2: X(t), y1: PAD.t, y2: h - PAD.b}, axis);
    const ago = Math.round((t1 - t) / 60);
    el("text", {x: X(t), y: h - 6, "text-anchor": "middle"}, axis).textContent =
      ago ? "-" + ago + " min" : "newest";
  }
  el("text", {x: PAD.l, y: 11, class: "title"}, svg).textContent = title;
  const clip = el("clipPath", {id: svg.id + "-clip"}, el("defs", {}, svg));
  el("rect", {x: PAD.l, y: PAD.t, width: w - PAD.l - PAD.r, height: h - PAD.t - PAD.b}, clip);
  const g = el("g", {"clip-path": "url(#" + svg.id + "-clip)"}, svg);
  return {X, Y, g};
}
// Runs of samples between which an angle does not wrap through north (0/360).
function runs(rows, key) {
  const out = [];
  let run = [];
  for (const r of rows) {
    if (r[key] === null) { if (run.length) out.push(run); run = []; continue; }
    const last = run[run.length - 1];
    if (last && Math.abs(r[key] - last[key]) > 180) { out.push(run); run = []; }
    run.push(r);
  }
  if (run.length) out.push(run);
  return out;
}
function eventText(e) {
  const num = (x, d, u) => x === null ? "-" : x.toFixed(d) + u;
  return e.kind + " " + new Date(e.t_unix_s * 1000).toISOString() + ", peak " +
    num(e.peak_g, 2, " g") + ", delta-v " + num(e.delta_v_mps, 1, " m/s") +
    (e.edr_id === null ? "" : ", EDR window " + e.edr_id);
}
function draw(rows, t0, t1, events) {
  const a = frame(document.getElementById("angles"), 0, 360, [0, 90, 180, 270, 360],
    "heading and GPS course, deg (true north)", t0, t1);
  // The driving events of the window, where they happened in time.
  for (const e of events) {
    if (e.t_unix_s < t0 || e.t_unix_s > t1) continue;
    const x = a.X(e.t_unix_s);
    const g = el("g", {class: "event", "data-kind": e.kind, "data-peak-g": e.peak_g,
      "data-t": e.t_unix_s}, a.g);
    el("line", {x1: x, x2: x, y1: a.Y(360), y2: a.Y(0)}, g);
    const peak = e.peak_g === null ? "" : " " + e.peak_g.toFixed(2) + " g";
    el("text", {x: x + 3, y: a.Y(360) + 11}, g).textContent = e.kind + peak;
    el("title", {}, g).textContent = eventText(e);
  }
  for (const run of runs(rows, "heading_deg")) {
    const s = r => r.heading_sigma_deg || 0;
    const upper = run.map(r => a.X(r.ts) + "," + a.Y(r.heading_deg + s(r)));
    const lower = run.slice().reverse().map(r => a.X(r.ts) + "," + a.Y(r.heading_deg - s(r)));
    el("polygon", {class: "band", points: upper.concat(lower).join(" ")}, a.g);
    const d = run.map((r, i) => (i ? "L" : "M") + a.X(r.ts).toFixed(1) + " " +
      a.Y(r.heading_deg).toFixed(1)).join(" ");
    el("path", {class: "heading", d: d}, a.g);
  }
  for (const r of rows) {
    if (r.cog_deg === null || !r.gps_ok) continue;
    el("circle", {class: "cog", cx: a.X(r.ts), cy: a.Y(r.cog_deg), r: 2.5}, a.g);
  }
  const kmh = rows.map(r => r.speed_mps === null ? null : r.speed_mps * 3.6);
  const top = Math.max(20, ...kmh.filter(v => v !== null)) * 1.1;
  const step = top > 150 ? 50 : (top > 60 ? 20 : 10);
  const ticks = [];
  for (let v = 0; v <= top; v += step) ticks.push(v);
  const sp = frame(document.getElementById("speed"), 0, top, ticks, "speed, km/h", t0, t1);
  const pts = rows.map((r, i) => [r.ts, kmh[i]]).filter(p => p[1] !== null);
  if (pts.length) {
    el("path", {class: "speed", d: pts.map((p, i) => (i ? "L" : "M") + sp.X(p[0]).toFixed(1) +
      " " + sp.Y(p[1]).toFixed(1)).join(" ")}, sp.g);
  }
  const st = frame(document.getElementById("states"), 0, 2, [], "GPS fix (upper), " +
    "magnetometer trusted (lower)", t0, t1);
  rows.forEach((r, i) => {
    const next = i + 1 < rows.length ? rows[i + 1].ts : Math.min(t1, r.ts + 1);
    const x = st.X(r.ts), w = Math.max(1, st.X(next) - x);
    el("rect", {x: x, y: st.Y(2), width: w, height: st.Y(1) - st.Y(2) - 2,
      class: r.gps_ok ? "state-ok gps" : "state-bad gps"}, st.g);
    el("rect", {x: x, y: st.Y(1), width: w, height: st.Y(0) - st.Y(1),
      class: r.mag_ok ? "state-ok mag" : "state-bad mag"}, st.g);
  });
}
function showNow(s) {
  const now = document.getElementById("now");
  if (!s) { now.textContent = "no record of this vehicle"; return; }
  const age = Date.now() / 1000 + skew - Date.parse(s.ingested_at) / 1000;
  const items = [["heading", fmt(s.heading_deg, 1) + "\\u00b0 \\u00b1 " +
    fmt(s.heading_sigma_deg, 1)], ["GPS course", fmt(s.cog_deg, 1) + "\\u00b0"],
    ["speed", fmt(s.speed_mps === null ? null : s.speed_mps * 3.6, 1) + " km/h"],
    ["GPS", s.gps_ok ? "fix" : "no fix", s.gps_ok], ["mag", s.mag_ok ? "ok" : "rejected",
    s.mag_ok], ["method", s.method], ["received", Math.max(0, age).toFixed(0) + " s ago"]];
  now.replaceChildren(...items.map(([k, v, ok]) => {
    const span = document.createElement("span");
    span.append(k + " ");
    const b = document.createElement("b"); b.textContent = v;
    if (ok !== undefined) b.className = ok ? "ok" : "bad";
    span.append(b); span.dataset.item = k;
    return span;
  }));
}
const base = "/api/v1/vehicles/" + encodeURIComponent(CONFIG.vehicle);
// The newest driving events (fleet/events.py), as text: kind, time, peak, delta-v, window.
function showEvents(events) {
  document.getElementById("events").replaceChildren(...events.map(e => {
    const li = document.createElement("li");
    li.textContent = eventText(e);
    return li;
  }));
}
// The newest event data recorder window the fleet has whole (fleet/edr.py): its summary's
// figures, and its longitudinal (red), lateral (blue) and resultant (dashed) delta-v against
// the time from the trigger.
async function showEdr() {
  const svg = document.getElementById("edr"), text = document.getElementById("edr-text");
  const r = await fetch(base + "/edr?limit=20", {credentials: "same-origin"});
  const wins = r.ok ? await r.json() : [];
  const win = wins.find(w => w.complete);
  if (!win) {
    text.textContent = wins.length ? "EDR window " + wins[0].edr_id + " arriving: " +
      wins[0].chunks_stored + " of " + wins[0].chunks + " chunks" : "";
    svg.replaceChildren(); delete svg.dataset.edr;
    return;
  }
  if (svg.dataset.edr === String(win.edr_id)) return;  // drawn already
  const one = await fetch(base + "/edr/" + win.edr_id, {credentials: "same-origin"});
  if (!one.ok) return;
  const s = (await one.json()).summary, dv = s.delta_v;
  const m = s.max_delta_v || {}, trig = s.trigger || {};
  const num = (x, d, u) => x === null || x === undefined ? "-" : x.toFixed(d) + u;
  text.textContent = "EDR window " + win.edr_id + " at " +
    new Date(trig.t_unix_s * 1000).toISOString() + ": max delta-v " +
    num(m.resultant_mps, 2, " m/s") + " at " + num(m.resultant_t_s, 2, " s") + ", peak " +
    num(s.peak_g, 1, " g") + ", speed " + num(trig.speed_mps, 1, " m/s") + ", heading " +
    num(trig.heading_deg, 1, "\u00b0") + (win.blocks_missing.length ?
      ", blocks missing (corrupt on the car) " + win.blocks_missing.join(" ") : "");
  svg.replaceChildren();
  if (!dv || dv.t_s.length < 2) return;
  const t = dv.t_s, lon = dv.longitudinal_mps, lat = dv.lateral_mps;
  const res = lon.map((v, i) => Math.hypot(v, lat[i]));
  const top = Math.max(0.5, ...res) * 1.1;
  const w = svg.clientWidth || 900, h = Number(svg.getAttribute("height"));
  svg.setAttribute("viewBox", "0 0 " + w + " " + h);
  const t0 = t[0], t1 = t[t.length - 1];
  const X = v => PAD.l + (v - t0) / (t1 - t0) * (w - PAD.l - PAD.r);
  const Y = v => h - PAD.b - (v + top) / (2 * top) * (h - PAD.t - PAD.b);
  const axis = el("g", {class: "axis"}, svg);
  for (const v of [-top, 0, top]) {
    el("line", {x1: PAD.l, x2: w - PAD.r, y1: Y(v), y2: Y(v)}, axis);
    el("text", {x: PAD.l - 6, y: Y(v) + 4, "text-anchor": "end"}, axis).textContent =
      v.toFixed(1);
  }
  for (let v = Math.ceil(t0); v <= t1; v += 1) {
    el("line", {x1: X(v), x2: X(v), y1: PAD.t, y2: h - PAD.b}, axis);
    el("text", {x: X(v), y: h - 6, "text-anchor": "middle"}, axis).textContent = v + " s";
  }
  el("text", {x: PAD.l, y: 11, class: "title"}, svg).textContent =
    "delta-v, m/s: longitudinal (red), lateral (blue), resultant (dashed); time from trigger";
  for (const [cls, ys] of [["dv-lon", lon], ["dv-lat", lat], ["dv-res", res]]) {
    el("path", {class: cls, d: ys.map((y, i) => (i ? "L" : "M") + X(t[i]).toFixed(1) + " " +
      Y(y).toFixed(1)).join(" ")}, svg);
  }
  svg.dataset.edr = String(win.edr_id);
}
async function refresh() {
  try {
    const latest = await fetch(base + "/latest", {credentials: "same-origin"});
    if (latest.status === 401) { location.href = "/login?next=" + location.pathname; return; }
    const s = latest.ok ? await latest.json() : null;
    showNow(s);
    // The window ends at the newest record (its time is the gateway's clock, which may be off).
    const t1 = s ? Date.parse(s.t) / 1000 : Date.now() / 1000 + skew;
    const t0 = t1 - CONFIG.window_s;
    const r = await fetch(base + "/track?start=" + t0.toFixed(3) + "&limit=20000",
      {credentials: "same-origin"});
    const rows = r.ok ? await r.json() : [];
    rows.forEach(row => { row.ts = Date.parse(row.t) / 1000; });
    document.getElementById("empty").textContent = rows.length ? "" :
      "no records in the " + (CONFIG.window_s / 60).toFixed(0) + " min before the newest";
    const er = await fetch(base + "/events?limit=20", {credentials: "same-origin"});
    const events = er.ok ? await er.json() : [];
    draw(rows, t0, t1, events);
    showEvents(events);
    document.body.dataset.samples = rows.length;
    await showEdr();
  } catch (e) { /* the next round tries again */ }
}
document.getElementById("live").addEventListener("click", async () => {
  const state = document.getElementById("live-state");
  const r = await fetch(base + "/live-tracking", {method: "POST", credentials: "same-origin",
    headers: {"Content-Type": "application/json", "X-CSRF-Token": CONFIG.csrf},
    body: JSON.stringify({minutes: 15})});
  state.textContent = r.ok ? "asked (the car acknowledges when it gets it)" :
    "refused: HTTP " + r.status;
});
refresh();
setInterval(refresh, 5000);
window.addEventListener("resize", refresh);
</script>
</body></html>
"""
