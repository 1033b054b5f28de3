// The maghand browser view: the hand over the coil array in 3D, the coil intensities, valid, warnings, residual.
//
// Plain Canvas 2D with a perspective projection written here (an orbit camera, some 60 lines): the scene is a
// few dozen line segments and dots, for which a WebGL library would be a large vendored dependency, and a 2D
// canvas draws in every browser, headless ones without a GPU included. Frames arrive over the WebSocket /ws
// (maghand.live.webview); the page draws the newest at the display's rate and never queues frames.
"use strict";

const FINGER_COLORS = ["#f6a", "#fa4", "#ee4", "#6d6", "#6cf"];
const PITCH_M = 0.04;  // the coil array drawn as a 6 x 6 grid without corners (maghand.layout)
const view = { yaw: -0.6, pitch: 0.9, distance: 0.65, target: [0, 0, 0.08] };
const state = { latest: null, drawnSeq: null, info: null, playing: true };
// What the page drew, for tests and for anyone scripting the page: counts and the recent frames' palms.
window.maghandView = { received: 0, drawn: 0, recent: [] };

const scene = document.getElementById("scene");
const ctx = scene.getContext("2d");
const heat = document.getElementById("heat");
const heatCtx = heat.getContext("2d");

function resize() {
  scene.width = scene.clientWidth * devicePixelRatio;
  scene.height = scene.clientHeight * devicePixelRatio;
}
window.addEventListener("resize", resize);
resize();

// -- camera: world (m, array frame, z up) to canvas pixels ---------------------------------------------------
function project(p) {
  const [x, y, z] = [p[0] - view.target[0], p[1] - view.target[1], p[2] - view.target[2]];
  const cy = Math.cos(view.yaw), sy = Math.sin(view.yaw), cp = Math.cos(view.pitch), sp = Math.sin(view.pitch);
  const xr = cy * x - sy * y, yr = sy * x + cy * y;   // turned about z by the yaw
  // the camera sits at elevation `pitch` on the -y side, `distance` from the target, looking at it
  const depth = view.distance + yr * cp - z * sp;
  const up = yr * sp + z * cp;
  const f = Math.min(scene.width, scene.height) * 1.2;
  return [scene.width / 2 + f * xr / depth, scene.height / 2 - f * up / depth];
}

function line(a, b, color, width) {
  const p = project(a), q = project(b);
  ctx.strokeStyle = color; ctx.lineWidth = width * devicePixelRatio;
  ctx.beginPath(); ctx.moveTo(p[0], p[1]); ctx.lineTo(q[0], q[1]); ctx.stroke();
}
function dot(a, color, radius) {
  const p = project(a);
  ctx.fillStyle = color; ctx.beginPath(); ctx.arc(p[0], p[1], radius * devicePixelRatio, 0, 2 * Math.PI); ctx.fill();
}

function drawArray() {
  for (let r = 0; r < 6; r++) for (let c = 0; c < 6; c++) {
    if ((r === 0 || r === 5) && (c === 0 || c === 5)) continue;
    const x = (c - 2.5) * PITCH_M, y = (r - 2.5) * PITCH_M, h = PITCH_M * 0.38;
    const corners = [[x - h, y - h, 0], [x + h, y - h, 0], [x + h, y + h, 0], [x - h, y + h, 0]];
    for (let k = 0; k < 4; k++) line(corners[k], corners[(k + 1) % 4], "#444", 1);
  }
  line([0, 0, 0], [0.05, 0, 0], "#a44", 2); line([0, 0, 0], [0, 0.05, 0], "#4a4", 2);
  line([0, 0, 0], [0, 0, 0.05], "#44a", 2);
}

function drawHand(frame) {
  if (!frame.joints) return;
  const palm = frame.palm;
  const bases = frame.joints.map(f => f[0]);
  const shade = frame.valid ? 1 : 0.45;
  for (let k = 0; k < bases.length; k++) line(palm, bases[k], `rgba(220,220,220,${shade})`, 2);
  for (let k = 1; k < bases.length; k++) line(bases[k - 1], bases[k], `rgba(220,220,220,${shade})`, 2);
  frame.joints.forEach((finger, f) => {
    for (let s = 0; s < 3; s++) line(finger[s], finger[s + 1], FINGER_COLORS[f], 4);
    finger.forEach(p => dot(p, FINGER_COLORS[f], 3));
  });
  dot(palm, "#fff", 5);
  (frame.markers || []).forEach(m => dot(m, frame.valid ? "#0ff" : "#f44", 4));
}

// The colour of a log-scale position t in [0, 1] (dark blue: 3 decades below the frame's largest |V|; yellow: it).
function heatColour(t) { return [255 * Math.min(1, 2 * t), 255 * Math.max(0, 2 * t - 1), 80 * (1 - t)]; }

function drawScale() {
  const scale = document.getElementById("heat-scale"), scaleCtx = scale.getContext("2d");
  const image = scaleCtx.createImageData(scale.width, 1);
  for (let x = 0; x < scale.width; x++) {
    const [r, g, b] = heatColour(x / (scale.width - 1));
    image.data.set([r, g, b, 255], 4 * x);
  }
  scaleCtx.putImageData(image, 0, 0);
}
drawScale();

function drawHeat(coils, range) {
  if (!coils) return;
  const image = heatCtx.createImageData(32, 7);
  const all = coils.flat().filter(v => v > 0);
  const [low, high] = range || [Math.max(...all, 1e-9) / 1000, Math.max(...all, 1e-9)];
  const top = Math.log10(high), bottom = Math.log10(low);
  coils.forEach((row, m) => row.forEach((v, c) => {
    const t = Math.max(0, Math.min(1, (Math.log10(Math.max(v, 1e-12)) - bottom) / (top - bottom)));
    const [r, g, b] = heatColour(t);
    image.data.set([r, g, b, 255], 4 * (m * 32 + c));
  }));
  heatCtx.putImageData(image, 0, 0);
  text("heat-low", `${low.toExponential(1)} V`);
  text("heat-high", `${high.toExponential(1)} V`);
}

function text(id, value) { document.getElementById(id).textContent = value; }

function drawPanel(frame) {
  text("seq", frame.seq);
  text("time", frame.device_time_us == null ? "–" : (frame.device_time_us * 1e-6).toFixed(3));
  text("hand", frame.hand_label || "–");
  const valid = document.getElementById("valid");
  valid.textContent = frame.valid ? "valid" : "not valid"; valid.className = frame.valid ? "valid" : "invalid";
  text("residual", frame.residual == null ? "–" : frame.residual.toFixed(2));
  text("latency", frame.latency_ms == null ? "–" : frame.latency_ms.toFixed(1));
  text("warnings", frame.warnings && frame.warnings.length ? frame.warnings.join(", ") : "none");
  text("palm", frame.palm ? frame.palm.map(v => (v * 1e3).toFixed(1)).join(", ") : "–");
  document.getElementById("calibration-row").hidden = !frame.calibration;  // maghand calibrate --live's prompt
  text("calibration", frame.calibration || "");
  if (state.info && state.info.mode === "replay") {
    document.getElementById("slider").value = frame.index;
    text("position", `${frame.index + 1} / ${state.info.frames}`);
  }
}

function draw() {
  requestAnimationFrame(draw);
  const frame = state.latest;
  if (!frame || frame.seq === state.drawnSeq && frame.index === state.drawnIndex) return;
  ctx.fillStyle = "#111"; ctx.fillRect(0, 0, scene.width, scene.height);
  drawArray(); drawHand(frame); drawHeat(frame.coils, frame.coil_range_v); drawPanel(frame);
  state.drawnSeq = frame.seq; state.drawnIndex = frame.index;
  const v = window.maghandView;
  v.drawn += 1;
  v.recent.push({ seq: frame.seq, palm: frame.palm, index: frame.index });
  if (v.recent.length > 2000) v.recent.shift();
}
requestAnimationFrame(draw);

// -- the stream ---------------------------------------------------------------------------------------------------
let socket = null;
function connect() {
  // the page's own query carries the view's token when it is shared beyond localhost (maghand.live.webview)
  socket = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws${location.search}`);
  socket.onopen = () => text("connection", "connected");
  socket.onclose = () => { text("connection", "disconnected: retrying"); setTimeout(connect, 1000); };
  socket.onmessage = event => {
    const message = JSON.parse(event.data);
    if (message.type === "info") {
      state.info = message; text("mode", message.mode === "replay" ? `· ${message.name}` : "· live");
      if (message.mode === "replay") {
        document.getElementById("controls").style.display = "block";
        document.getElementById("slider").max = message.frames - 1;
      }
    } else if (message.type === "frame") {
      state.latest = message; window.maghandView.received += 1;
    }
  };
}
connect();

function send(message) { if (socket && socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify(message)); }
document.getElementById("slider").addEventListener("input", e => send({ seek: Number(e.target.value) }));
document.getElementById("play").addEventListener("click", () => {
  state.playing = !state.playing; send({ play: state.playing });
  text("play", state.playing ? "pause" : "play");
});

// -- orbit: drag to turn, wheel to zoom ---------------------------------------------------------------------------
let dragging = null;
scene.addEventListener("pointerdown", e => { dragging = [e.clientX, e.clientY]; scene.setPointerCapture(e.pointerId); });
scene.addEventListener("pointerup", () => { dragging = null; });
scene.addEventListener("pointermove", e => {
  if (!dragging) return;
  view.yaw += (e.clientX - dragging[0]) * 0.01;
  view.pitch = Math.max(0.05, Math.min(1.55, view.pitch + (e.clientY - dragging[1]) * 0.01));
  dragging = [e.clientX, e.clientY]; state.drawnSeq = null;
});
scene.addEventListener("wheel", e => {
  view.distance = Math.max(0.2, Math.min(2, view.distance * (1 + e.deltaY * 0.001))); state.drawnSeq = null;
  e.preventDefault();
}, { passive: false });
