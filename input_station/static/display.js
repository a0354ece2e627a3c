// The predictive display: draws the scene's geoms (boxes, cylinders, capsules, spheres, the table plane)
// on two canvases with a small perspective camera and a z-buffered software rasterizer (no WebGL needed,
// so it draws the same in a headless browser), from the input station's server-sent snapshots
// (/display/events). Drag a view to orbit, scroll to zoom.
"use strict";

const PIPELINE = ["sent", "acknowledged", "received", "planning", "simulating", "learning", "deploying"];
const FINAL = new Set(["succeeded", "failed", "rejected", "cancelled"]);
const seenStates = new Map(); // job id -> the states this page has shown, in order
const LIGHT = norm([0.35, -0.5, 1.0]);

function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
function add(a, b) { return [a[0] + b[0], a[1] + b[1], a[2] + b[2]]; }
function scale(a, s) { return [a[0] * s, a[1] * s, a[2] * s]; }
function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
function norm(a) { const n = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / n, a[1] / n, a[2] / n]; }
// MuJoCo's geom_xmat is row-major: world = pos + R · local.
function toWorld(g, p) {
  const m = g.mat;
  return [g.pos[0] + m[0] * p[0] + m[1] * p[1] + m[2] * p[2],
          g.pos[1] + m[3] * p[0] + m[4] * p[1] + m[5] * p[2],
          g.pos[2] + m[6] * p[0] + m[7] * p[1] + m[8] * p[2]];
}
function rotate(g, v) {
  const m = g.mat;
  return [m[0] * v[0] + m[1] * v[1] + m[2] * v[2], m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
          m[6] * v[0] + m[7] * v[1] + m[8] * v[2]];
}

// Triangles [p0, p1, p2] (world coordinates) of one geom's surface: boxes, cylinders, capsules (a
// cylinder with two hemispheres), spheres and the table plane, as MuJoCo sizes them.
function triangles(g) {
  const s = g.size, out = [];
  const quad = (a, b, c, d) => { out.push([a, b, c], [a, c, d]); };
  const at = (p) => toWorld(g, p);
  if (g.type === "box" || g.type === "plane") {
    const h = g.type === "plane" ? [s[0], s[1], 0] : s;
    const c = [];
    for (let i = 0; i < 8; i++) c.push(at([(i & 1 ? 1 : -1) * h[0], (i & 2 ? 1 : -1) * h[1], (i & 4 ? 1 : -1) * h[2]]));
    if (g.type === "plane") { quad(c[4], c[5], c[7], c[6]); return out; }
    for (const f of [[0, 2, 6, 4], [1, 5, 7, 3], [0, 4, 5, 1], [2, 3, 7, 6], [0, 1, 3, 2], [4, 6, 7, 5]]) {
      quad(c[f[0]], c[f[1]], c[f[2]], c[f[3]]);
    }
  } else if (g.type === "cylinder" || g.type === "capsule") {
    const r = s[0], h = s[1], k = g.type === "cylinder" ? 24 : 12;
    const ring = (z, rr) => Array.from({ length: k }, (_, i) => {
      const a = (2 * Math.PI * i) / k;
      return at([rr * Math.cos(a), rr * Math.sin(a), z]);
    });
    const top = ring(h, r), bottom = ring(-h, r);
    for (let i = 0; i < k; i++) quad(bottom[i], bottom[(i + 1) % k], top[(i + 1) % k], top[i]);
    if (g.type === "cylinder") {
      const ct = at([0, 0, h]), cb = at([0, 0, -h]);
      for (let i = 0; i < k; i++) { out.push([ct, top[i], top[(i + 1) % k]], [cb, bottom[(i + 1) % k], bottom[i]]); }
    } else {
      for (const sign of [1, -1]) { // hemispheres in four latitude bands
        let prev = sign > 0 ? top : bottom;
        for (let j = 1; j <= 4; j++) {
          const phi = (j / 4) * (Math.PI / 2);
          const next = j === 4 ? Array(k).fill(at([0, 0, sign * (h + r)]))
                               : ring(sign * (h + r * Math.sin(phi)), r * Math.cos(phi));
          for (let i = 0; i < k; i++) quad(prev[i], prev[(i + 1) % k], next[(i + 1) % k], next[i]);
          prev = next;
        }
      }
    }
  } else if (g.type === "sphere") {
    const r = s[0], k = 12, rows = 6;
    let prev = Array(k).fill(at([0, 0, -r]));
    for (let j = 1; j <= rows; j++) {
      const phi = -Math.PI / 2 + (j / rows) * Math.PI;
      const next = Array.from({ length: k }, (_, i) => {
        const a = (2 * Math.PI * i) / k;
        return at([r * Math.cos(phi) * Math.cos(a), r * Math.cos(phi) * Math.sin(a), r * Math.sin(phi)]);
      });
      for (let i = 0; i < k; i++) quad(prev[i], prev[(i + 1) % k], next[(i + 1) % k], next[i]);
      prev = next;
    }
  }
  return out;
}

class View {
  constructor(canvas, label) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.label = label;
    this.az = -0.95; this.el = 0.62; this.dist = 1.05; this.target = [0.0, 0.07, 0.04];
    this.geoms = []; this.extras = null; this.note = "";
    let drag = null;
    canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
    window.addEventListener("mouseup", () => { drag = null; });
    window.addEventListener("mousemove", (e) => {
      if (!drag) return;
      this.az -= (e.clientX - drag[0]) * 0.01;
      this.el = Math.max(0.05, Math.min(1.5, this.el + (e.clientY - drag[1]) * 0.01));
      drag = [e.clientX, e.clientY];
      this.draw();
    });
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.dist = Math.max(0.3, Math.min(3, this.dist * (e.deltaY > 0 ? 1.1 : 0.9)));
      this.draw();
    }, { passive: false });
  }

  setCamera() {
    const ce = Math.cos(this.el);
    this.eye = add(this.target, scale([ce * Math.cos(this.az), ce * Math.sin(this.az), Math.sin(this.el)], this.dist));
    this.f = norm(sub(this.target, this.eye));
    this.r = norm(cross(this.f, [0, 0, 1]));
    this.u = cross(this.r, this.f);
    this.focal = this.canvas.height * 1.3;
  }

  project(p) {
    const v = sub(p, this.eye), z = dot(v, this.f);
    if (z < 0.02) return null;
    const s = this.focal / z;
    return [this.canvas.width / 2 + dot(v, this.r) * s, this.canvas.height / 2 - dot(v, this.u) * s, z];
  }

  update(geoms, extras, note) { this.geoms = geoms; this.extras = extras; this.note = note; this.draw(); }

  draw() {
    const ctx = this.ctx, W = this.canvas.width, H = this.canvas.height;
    this.setCamera();
    if (!this.image || this.image.width !== W || this.image.height !== H) {
      this.image = ctx.createImageData(W, H);
      this.depth = new Float32Array(W * H);
    }
    const px = this.image.data, depth = this.depth;
    for (let i = 0; i < W * H; i++) { px[4 * i] = 13; px[4 * i + 1] = 15; px[4 * i + 2] = 18; px[4 * i + 3] = 255; }
    depth.fill(Infinity);
    for (const g of this.geoms) {
      if (g.part === "table" && g.type !== "plane") continue; // the slab under the table top is never seen
      const grid = g.type === "plane";
      for (const t of triangles(g)) this.raster(t, g.rgba, grid);
    }
    ctx.putImageData(this.image, 0, 0);
    if (this.extras) this.drawExtras(this.extras);
    ctx.fillStyle = "#c8ccd4";
    ctx.font = "13px system-ui, sans-serif";
    ctx.fillText(this.label, 10, 18);
    if (this.note) ctx.fillText(this.note, 10, H - 10);
  }

  // One triangle into the z-buffered image: flat, two-sided Lambert shading; the table gets a 10 cm grid
  // (world x, y interpolated perspective-correctly).
  raster(t, rgba, grid) {
    const W = this.canvas.width, H = this.canvas.height, px = this.image.data, depth = this.depth;
    const p = t.map((v) => this.project(v));
    if (p[0] === null || p[1] === null || p[2] === null) return;
    let n = norm(cross(sub(t[1], t[0]), sub(t[2], t[0])));
    if (dot(n, sub(this.eye, t[0])) < 0) n = scale(n, -1);
    const shade = 0.38 + 0.62 * Math.max(0, dot(n, LIGHT));
    const r = 255 * Math.min(1, rgba[0] * shade), gr = 255 * Math.min(1, rgba[1] * shade);
    const b = 255 * Math.min(1, rgba[2] * shade);
    const [x0, y0, z0] = p[0], [x1, y1, z1] = p[1], [x2, y2, z2] = p[2];
    const area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0);
    if (Math.abs(area) < 1e-9) return;
    const minX = Math.max(0, Math.floor(Math.min(x0, x1, x2))), maxX = Math.min(W - 1, Math.ceil(Math.max(x0, x1, x2)));
    const minY = Math.max(0, Math.floor(Math.min(y0, y1, y2))), maxY = Math.min(H - 1, Math.ceil(Math.max(y0, y1, y2)));
    const iz0 = 1 / z0, iz1 = 1 / z1, iz2 = 1 / z2;
    for (let y = minY; y <= maxY; y++) {
      const sy = y + 0.5;
      for (let x = minX; x <= maxX; x++) {
        const sx = x + 0.5;
        const w0 = ((x1 - sx) * (y2 - sy) - (x2 - sx) * (y1 - sy)) / area;
        const w1 = ((x2 - sx) * (y0 - sy) - (x0 - sx) * (y2 - sy)) / area;
        const w2 = 1 - w0 - w1;
        if (w0 < 0 || w1 < 0 || w2 < 0) continue;
        const iz = w0 * iz0 + w1 * iz1 + w2 * iz2, z = 1 / iz, i = y * W + x;
        if (z >= depth[i]) continue;
        depth[i] = z;
        let k = 1;
        if (grid) {
          const wx = (w0 * t[0][0] * iz0 + w1 * t[1][0] * iz1 + w2 * t[2][0] * iz2) * z;
          const wy = (w0 * t[0][1] * iz0 + w1 * t[1][1] * iz1 + w2 * t[2][1] * iz2) * z;
          const fx = Math.abs(wx * 10 - Math.round(wx * 10)), fy = Math.abs(wy * 10 - Math.round(wy * 10));
          if (Math.min(fx, fy) < 0.02 * z) k = 0.82;
        }
        px[4 * i] = r * k; px[4 * i + 1] = gr * k; px[4 * i + 2] = b * k;
      }
    }
  }

  drawExtras(x) {
    const ctx = this.ctx;
    if (x.device && x.proxy && x.depth > 0) { // the device inside the surface, tied to the virtual hand
      const d = this.project(x.device), p = this.project(x.proxy);
      if (d && p) {
        ctx.strokeStyle = "#ff5a5a"; ctx.setLineDash([4, 3]); ctx.lineWidth = 1.5;
        ctx.beginPath(); ctx.moveTo(p[0], p[1]); ctx.lineTo(d[0], d[1]); ctx.stroke(); ctx.setLineDash([]);
        ctx.beginPath(); ctx.arc(d[0], d[1], 4, 0, 2 * Math.PI); ctx.stroke();
      }
    }
    const f = x.force || [0, 0, 0], mag = Math.hypot(f[0], f[1], f[2]);
    if (x.proxy && mag > 1e-3) { // the force on the operator's hand, 1 cm per newton
      const a = this.project(x.proxy), b = this.project(add(x.proxy, scale(f, 0.01)));
      if (a && b) {
        ctx.strokeStyle = "#ffd24a"; ctx.lineWidth = 3;
        ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
        const ang = Math.atan2(b[1] - a[1], b[0] - a[0]);
        ctx.beginPath(); ctx.moveTo(b[0], b[1]);
        ctx.lineTo(b[0] - 9 * Math.cos(ang - 0.4), b[1] - 9 * Math.sin(ang - 0.4));
        ctx.lineTo(b[0] - 9 * Math.cos(ang + 0.4), b[1] - 9 * Math.sin(ang + 0.4));
        ctx.closePath(); ctx.fillStyle = "#ffd24a"; ctx.fill();
      }
    }
  }
}

function fmtAge(s) {
  if (s === null || s === undefined) return "—";
  return s < 1 ? `${Math.round(s * 1000)} ms` : s < 120 ? `${s.toFixed(1)} s` : `${(s / 60).toFixed(1)} min`;
}
function fmt(v, digits = 3) { return v === null || v === undefined ? "—" : Number(v).toFixed(digits); }
function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
}

function progress(job, maxUpdates) {
  if (FINAL.has(job.state)) return 1;
  if (job.state === "learning") return 0.55 + 0.3 * Math.min(1, (job.update_count || 0) / (maxUpdates || 100));
  const i = PIPELINE.indexOf(job.state);
  return i < 0 ? 0 : (i + 1) / (PIPELINE.length + 1);
}

function renderJobs(jobs, maxUpdates) {
  const body = document.querySelector("#jobs tbody");
  body.replaceChildren();
  if (!jobs.length) {
    const tr = el("tr", { class: "empty" });
    tr.appendChild(el("td", { colspan: "10" }, "no jobs yet"));
    body.appendChild(tr);
    return;
  }
  for (const job of jobs) {
    const seen = seenStates.get(job.job_id) || [];
    if (seen[seen.length - 1] !== job.state) seen.push(job.state);
    seenStates.set(job.job_id, seen);
    const tr = el("tr", { "data-job-id": job.job_id, "data-state": job.state, "data-history": seen.join(" ") });
    tr.appendChild(el("td", { title: job.job_id }, job.job_id.slice(0, 8)));
    tr.appendChild(el("td", {}, job.object_kind || "—"));
    tr.appendChild(el("td", {}, job.source || "—"));
    const st = el("td");
    st.appendChild(el("span", { class: `state ${job.state}` }, job.state));
    tr.appendChild(st);
    const bar = el("div", { class: "bar" }), fill = el("div");
    fill.style.width = `${Math.round(100 * progress(job, maxUpdates))}%`;
    bar.appendChild(fill);
    const pt = el("td"); pt.appendChild(bar); tr.appendChild(pt);
    tr.appendChild(el("td", {}, String(job.update_count ?? 0)));
    tr.appendChild(el("td", {}, fmt(job.best_cost)));
    tr.appendChild(el("td", {}, job.fingers === null || job.fingers === undefined ? "—" : String(job.fingers)));
    tr.appendChild(el("td", { title: "age of the avatar's latest status" }, fmtAge(job.status_age_s)));
    const states = job.history.map((h) => h.state);
    tr.appendChild(el("td", { class: "history" }, ["sent", ...states].join(" → ")));
    body.appendChild(tr);
  }
}

const localView = new View(document.getElementById("local-canvas"), "what the operator feels now");
const remoteView = new View(document.getElementById("remote-canvas"), "the avatar's last report");
let frames = 0;

function update(s) {
  frames += 1;
  document.body.dataset.connected = "true";
  document.body.dataset.frames = String(frames);
  const link = document.getElementById("link");
  link.dataset.reachable = String(s.link.reachable);
  link.textContent = `link: ${s.link.reachable ? "up" : "unreachable"} · one way ${fmtAge(s.link.expected_delay_s)}`
    + ` · direct teleoperation RTT ${fmtAge(s.link.direct_rtt_s)}`;
  const dev = s.local.device;
  const hap = document.getElementById("haptics");
  const lat = dev && dev.latency;
  hap.textContent = lat && lat.count
    ? `haptics: p50 ${fmt(lat.p50_ms)} ms · p99 ${fmt(lat.p99_ms)} ms · ${lat.count} poses`
    : "haptics: no device";
  document.getElementById("stream").textContent = `display: live (${frames})`;
  const extras = dev && dev.proxy ? { device: dev.device, proxy: dev.proxy, force: dev.force, depth: dev.depth } : null;
  const f = dev ? Math.hypot(...dev.force) : 0;
  const rec = dev && dev.recording;
  let caption = dev && dev.proxy
    ? `force ${f.toFixed(2)} N${dev.contact ? ` · in contact, ${(dev.depth * 1000).toFixed(1)} mm deep` : ""}`
      + (dev.grasp_fingers.length ? ` · holding with ${dev.grasp_fingers.join(", ")}` : "")
      + ` · last pose ${fmtAge(dev.pose_age_s)} ago`
    : "no device pose yet (the hand where demonstrations start)";
  if (rec && rec.recording) caption += ` · ● recording the ${rec.object}: ${rec.samples} samples, ${rec.duration_s.toFixed(1)} s`;
  document.getElementById("device").textContent = caption;
  localView.update(s.local.geoms, extras, dev && dev.world_age_s !== null && dev.world_age_s !== undefined
    ? `objects from the report of ${fmtAge(dev.world_age_s)} ago` : "objects at the scene's default poses");
  const age = s.remote.report_age_s;
  const tag = document.getElementById("world-age");
  tag.textContent = age === null ? "no report yet" : `as reported ${fmtAge(age)} ago`;
  tag.dataset.age = age === null ? "" : String(age);
  document.getElementById("world").textContent = s.remote.world_seq === null
    ? "no report yet: the scene's default poses"
    : `report #${s.remote.world_seq}, made ${fmtAge(age)} ago, received ${fmtAge(s.remote.received_age_s)} ago`;
  remoteView.update(s.remote.geoms, null, age === null ? "" : `${fmtAge(age)} old`);
  renderJobs(s.jobs, s.max_updates);
}

function connect() {
  const es = new EventSource("/display/events?hz=5");
  es.addEventListener("state", (e) => update(JSON.parse(e.data)));
  es.onerror = () => {
    document.body.dataset.connected = "false";
    document.getElementById("stream").textContent = "display: reconnecting…";
  };
}
connect();
