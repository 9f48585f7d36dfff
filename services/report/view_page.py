"""The live view's web page: one HTML document with its own canvas renderer (no libraries).

The page fetches ``/scene.json`` once (static objects, robot names and colours, the
cell's bounds) and then listens to ``/events`` (server-sent events): ``frame`` events
carry every robot's capsules in world coordinates, its current path (tool positions)
and its label; ``voxels`` events carry the reserved voxel centres of each robot when
they change. It draws with a perspective projection of the world frame (z up) onto a
2D ``<canvas>``, far to near (painter's order); drag to orbit, wheel to zoom.

Robot links are filled with the robot's exact colour (``scene.robots[i].colour``) — the
browser test looks for those pixels; everything else is drawn in other shades.
"""

from __future__ import annotations

PAGE = r"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<title>multiflex view</title>
<style>
  html, body { margin: 0; height: 100%; background: #ffffff; overflow: hidden;
               font-family: sans-serif; }
  canvas { display: block; width: 100vw; height: 100vh; }
  #hud { position: absolute; left: 10px; top: 8px; font-size: 13px; color: #222;
         background: rgba(255,255,255,0.85); padding: 4px 8px; border-radius: 4px;
         white-space: pre; pointer-events: none; }
</style></head>
<body>
<canvas id="c"></canvas>
<div id="hud">multiflex view: connecting…</div>
<script>
"use strict";
const canvas = document.getElementById("c");
const ctx = canvas.getContext("2d");
const hud = document.getElementById("hud");
let scene = null, frame = null, voxels = {}, frames = 0, lastFrameAt = 0;
const cam = { az: -1.2, el: 0.45, zoom: 1.45, target: [0, 0, 0.25], D: 3.2 };

function resize() {
  canvas.width = window.innerWidth; canvas.height = window.innerHeight;
}
window.addEventListener("resize", () => { resize(); draw(); });
resize();

function project(p) {
  const ca = Math.cos(cam.az), sa = Math.sin(cam.az), ce = Math.cos(cam.el), se = Math.sin(cam.el);
  const x = p[0] - cam.target[0], y = p[1] - cam.target[1], z = p[2] - cam.target[2];
  const u = -sa * x + ca * y;
  const v = -se * ca * x - se * sa * y + ce * z;
  const w = ce * ca * x + ce * sa * y + se * z;       // towards the camera
  const persp = cam.D / Math.max(0.2, cam.D - w);
  const s = Math.min(canvas.width, canvas.height) * 0.55 * cam.zoom * persp;
  return [canvas.width / 2 + s * u, canvas.height * 0.55 - s * v, w, s];
}

function shade(hex, f) {   // f < 1 darker, > 1 lighter (towards white)
  const n = parseInt(hex.slice(1), 16);
  let r = (n >> 16) & 255, g = (n >> 8) & 255, b = n & 255;
  if (f <= 1) { r *= f; g *= f; b *= f; }
  else { const k = f - 1; r += (255 - r) * k; g += (255 - g) * k; b += (255 - b) * k; }
  return "rgb(" + Math.round(r) + "," + Math.round(g) + "," + Math.round(b) + ")";
}

function boxCorners(b) {
  const out = [];
  for (const sx of [-1, 1]) for (const sy of [-1, 1]) for (const sz of [-1, 1]) {
    const l = [sx * b.half[0], sy * b.half[1], sz * b.half[2]];
    const R = b.rot;
    out.push([
      b.center[0] + R[0][0] * l[0] + R[0][1] * l[1] + R[0][2] * l[2],
      b.center[1] + R[1][0] * l[0] + R[1][1] * l[1] + R[1][2] * l[2],
      b.center[2] + R[2][0] * l[0] + R[2][1] * l[1] + R[2][2] * l[2]]);
  }
  return out;
}
const BOX_FACES = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]];

function drawFloor() {
  if (!scene) return;
  const lo = scene.bounds.lo, hi = scene.bounds.hi;
  ctx.strokeStyle = "#e4e4e4"; ctx.lineWidth = 1;
  const step = 0.1;
  for (let x = Math.ceil(lo[0] / step) * step; x <= hi[0] + 1e-9; x += step) {
    const a = project([x, lo[1], 0]), b = project([x, hi[1], 0]);
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
  }
  for (let y = Math.ceil(lo[1] / step) * step; y <= hi[1] + 1e-9; y += step) {
    const a = project([lo[0], y, 0]), b = project([hi[0], y, 0]);
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
  }
  const o = project([0, 0, 0]);
  for (const [d, col] of [[[0.15, 0, 0], "#d62728"], [[0, 0.15, 0], "#2ca02c"], [[0, 0, 0.15], "#1f3fbf"]]) {
    const e = project(d); ctx.strokeStyle = col; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(o[0], o[1]); ctx.lineTo(e[0], e[1]); ctx.stroke();
  }
}

// every drawable is {depth, draw()} and drawn far to near
function staticItems(items, under) {
  for (const b of scene.boxes) {
    const c = boxCorners(b).map(project);
    const big = b.half[0] > 0.5 && b.half[1] > 0.5;   // the table: drawn first, under everything
    for (const f of BOX_FACES) {
      const depth = (c[f[0]][2] + c[f[1]][2] + c[f[2]][2] + c[f[3]][2]) / 4;
      (big ? under : items).push({ depth: depth, draw: () => {
        ctx.beginPath(); ctx.moveTo(c[f[0]][0], c[f[0]][1]);
        for (let k = 1; k < 4; k++) ctx.lineTo(c[f[k]][0], c[f[k]][1]);
        ctx.closePath();
        ctx.fillStyle = big ? "rgba(205,200,190,0.45)" : "rgba(150,150,155,0.55)";
        ctx.fill(); ctx.strokeStyle = "rgba(90,90,90,0.6)"; ctx.lineWidth = 1; ctx.stroke();
      }});
    }
  }
  for (const s of scene.capsules) capsuleItems(items, s.a, s.b, s.r, "#8a8a8a", "#8a8a8a",
    Math.max(1, Math.min(6, Math.ceil(Math.hypot(s.b[0] - s.a[0], s.b[1] - s.a[1], s.b[2] - s.a[2]) / 0.1))));
}

function capsuleItems(items, a, b, r, fill, edge, nseg) {
  // one item per capsule (split only when asked: long static capsules)
  const n = nseg || 1;
  for (let k = 0; k < n; k++) {
    const p0 = [0, 1, 2].map(i => a[i] + (b[i] - a[i]) * k / n);
    const p1 = [0, 1, 2].map(i => a[i] + (b[i] - a[i]) * (k + 1) / n);
    const A = project(p0), B = project(p1);
    items.push({ depth: (A[2] + B[2]) / 2, draw: () => {
      const w = Math.max(2, 2 * r * (A[3] + B[3]) / 2);
      ctx.lineCap = "round";
      ctx.strokeStyle = edge; ctx.lineWidth = w + 2;
      ctx.beginPath(); ctx.moveTo(A[0], A[1]); ctx.lineTo(B[0], B[1]); ctx.stroke();
      ctx.strokeStyle = fill; ctx.lineWidth = w;
      ctx.beginPath(); ctx.moveTo(A[0], A[1]); ctx.lineTo(B[0], B[1]); ctx.stroke();
    }});
  }
}

function drawVoxels() {
  if (!scene) return;
  const h = scene.voxel_size;
  scene.robots.forEach((rb) => {
    const v = voxels[rb.name];
    if (!v || !v.length) return;
    ctx.fillStyle = rb.voxel_colour;
    for (const c of v) {
      const P = project(c);
      const s = Math.max(1.5, h * P[3] * 0.8);
      ctx.fillRect(P[0] - s / 2, P[1] - s / 2, s, s);
    }
  });
}

function drawPaths() {
  scene.robots.forEach((rb) => {
    const st = frame && frame.robots[rb.name];
    if (!st || !st.path || st.path.length < 2) return;
    ctx.strokeStyle = rb.path_colour; ctx.lineWidth = 2; ctx.setLineDash([6, 4]);
    ctx.beginPath();
    st.path.forEach((p, k) => { const P = project(p); if (k === 0) ctx.moveTo(P[0], P[1]); else ctx.lineTo(P[0], P[1]); });
    ctx.stroke(); ctx.setLineDash([]);
    const E = project(st.path[st.path.length - 1]);
    ctx.fillStyle = rb.path_colour; ctx.beginPath(); ctx.arc(E[0], E[1], 4, 0, 2 * Math.PI); ctx.fill();
  });
}

function drawLabels() {
  ctx.font = "13px sans-serif"; ctx.textBaseline = "middle";
  scene.robots.forEach((rb) => {
    const st = frame && frame.robots[rb.name];
    if (!st || !st.top) return;
    const P = project(st.top);
    const text = st.label;
    const w = ctx.measureText(text).width + 12;
    const x = Math.min(Math.max(4, P[0] - w / 2), canvas.width - w - 4), y = Math.max(14, P[1] - 34);
    ctx.fillStyle = st.waiting ? "rgba(255,235,235,0.95)" : "rgba(255,255,255,0.92)";
    ctx.strokeStyle = rb.path_colour; ctx.lineWidth = 1.5;
    ctx.beginPath(); ctx.rect(x, y - 11, w, 22); ctx.fill(); ctx.stroke();
    ctx.fillStyle = st.waiting ? "#b00000" : "#222"; ctx.fillText(text, x + 6, y);
    ctx.strokeStyle = rb.path_colour; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(P[0], P[1]); ctx.lineTo(Math.min(Math.max(P[0], x), x + w), y + 11); ctx.stroke();
  });
}

function draw() {
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.fillStyle = "#ffffff"; ctx.fillRect(0, 0, canvas.width, canvas.height);
  if (!scene) return;
  drawFloor();
  const items = [], under = [];
  staticItems(items, under);
  if (frame) {
    scene.robots.forEach((rb) => {
      const st = frame.robots[rb.name];
      if (!st) return;
      for (const c of st.caps) capsuleItems(items, [c[0], c[1], c[2]], [c[3], c[4], c[5]], c[6], rb.colour, rb.edge_colour);
    });
  }
  under.sort((p, q) => p.depth - q.depth);
  for (const it of under) it.draw();
  drawVoxels();
  items.sort((p, q) => p.depth - q.depth);
  for (const it of items) it.draw();
  drawPaths();
  drawLabels();
  const age = frame ? ((performance.now() - lastFrameAt) / 1000).toFixed(1) : "—";
  hud.textContent = "multiflex view — cell " + scene.cell + " (" + scene.source + ")\n" +
    (frame ? ("t " + frame.t.toFixed(2) + " s   frames " + frames + "   last " + age + " s ago\n" + frame.info) : "waiting for robot states…");
}

let drag = null;
canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY, cam.az, cam.el]; });
window.addEventListener("mouseup", () => { drag = null; });
window.addEventListener("mousemove", (e) => {
  if (!drag) return;
  cam.az = drag[2] - (e.clientX - drag[0]) * 0.01;
  cam.el = Math.max(-0.2, Math.min(1.5, drag[3] + (e.clientY - drag[1]) * 0.01));
  draw();
});
canvas.addEventListener("wheel", (e) => { e.preventDefault(); cam.zoom *= Math.exp(-e.deltaY * 0.001); draw(); }, { passive: false });

function connect() {
  const es = new EventSource("events");
  es.addEventListener("frame", (e) => { frame = JSON.parse(e.data); frames++; lastFrameAt = performance.now(); draw(); });
  es.addEventListener("voxels", (e) => { voxels = JSON.parse(e.data); draw(); });
  es.onerror = () => { hud.textContent = "multiflex view: connection lost, retrying…"; };
}

fetch("scene.json").then((r) => r.json()).then((s) => {
  scene = s;
  cam.target = s.target;
  draw(); connect();
});
setInterval(draw, 500);
</script>
</body></html>
"""
