// The operator console: the local model in 3-D (three.js, served by the station), the hand driven by
// keyboard, mouse and gamepad as one more device on the station's device stream (WebSocket
// /console/device), the god-object's answer drawn as it arrives, record / replay / submit, and the jobs'
// delayed stories (server-sent /console/events). Frames: the table's, z up, metres; poses are
// (x, y, z, roll, pitch, yaw) with R = Rz(yaw) Ry(pitch) Rx(roll), MuJoCo's quaternions (w, x, y, z).
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

const SPEED = 0.12; // m/s while a key is held
const TURN = 0.8; // rad/s
const SLOW = 0.25; // with Shift
const GRIP_RATE = 1 / 0.6; // the hand closes fully in 0.6 s
const KEEPALIVE = 0.1; // s between pose messages when nothing changes
const FINAL = new Set(["succeeded", "failed", "rejected", "cancelled"]);
const $ = (id) => document.getElementById(id);

// ------------------------------------------------------------------------------------------------ state
const mmt = {
  scene: null, // /console/scene
  pose: [-0.25, -0.15, 0.3, 0, 0, 0], // what the operator commands (the device)
  grip: 0,
  gripTarget: 0,
  answer: null, // the station's latest answer (the virtual hand, the force)
  inputId: 0,
  latencies: [], // ms: input event → the answer to it drawn
  arrivals: [], // ms: input event → the answer to it received (the rest of a latency waits for a frame)
  pendingInputs: [], // [input id, event time, answer received] waiting for their answer to be drawn
  frames: 0,
  frameGaps: [],
  answers: 0,
  jobs: [],
  planFor: null,
  errors: [],
};
window.mmt = mmt;
const keys = new Set();
let token = "";

// ------------------------------------------------------------------------------------------------ three
const host = $("view");
const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
let pixelRatio = Math.min(window.devicePixelRatio || 1, 1);
renderer.setPixelRatio(pixelRatio);
renderer.setSize(host.clientWidth, host.clientHeight);
host.appendChild(renderer.domElement);
renderer.domElement.tabIndex = 0;
const scene3 = new THREE.Scene();
scene3.background = new THREE.Color(0x0d0f12);
const camera = new THREE.PerspectiveCamera(45, host.clientWidth / host.clientHeight, 0.01, 20);
camera.up.set(0, 0, 1);
camera.position.set(-0.55, -1.0, 0.75);
const controls = new OrbitControls(camera, renderer.domElement);
controls.target.set(-0.05, 0.0, 0.08);
controls.update();
scene3.add(new THREE.HemisphereLight(0xdde6ff, 0x302820, 1.4));
const sun = new THREE.DirectionalLight(0xffffff, 1.6);
sun.position.set(0.6, -0.8, 1.6);
scene3.add(sun);
const grid = new THREE.GridHelper(1.6, 16, 0x6a5a48, 0x6a5a48);
grid.rotation.x = Math.PI / 2;
grid.position.z = 0.0005;
scene3.add(grid);
window.addEventListener("resize", () => {
  renderer.setSize(host.clientWidth, host.clientHeight);
  camera.aspect = host.clientWidth / host.clientHeight;
  camera.updateProjectionMatrix();
});

function quatOf(wxyz) { return new THREE.Quaternion(wxyz[1], wxyz[2], wxyz[3], wxyz[0]); }
function eulerQuat(rpy) { return new THREE.Quaternion().setFromEuler(new THREE.Euler(rpy[0], rpy[1], rpy[2], "ZYX")); }

// One geom as a mesh in its body's frame (MuJoCo's sizes: half extents, radius and half length).
function geomMesh(g, material) {
  const s = g.size;
  let geo;
  if (g.type === "box") geo = new THREE.BoxGeometry(2 * s[0], 2 * s[1], 2 * s[2]);
  else if (g.type === "sphere") geo = new THREE.SphereGeometry(s[0], 20, 14);
  else if (g.type === "cylinder") geo = new THREE.CylinderGeometry(s[0], s[0], 2 * s[1], 28).rotateX(Math.PI / 2);
  else if (g.type === "capsule") geo = new THREE.CapsuleGeometry(s[0], 2 * s[1], 6, 14).rotateX(Math.PI / 2);
  else if (g.type === "plane") geo = new THREE.PlaneGeometry(2 * (s[0] || 0.8), 2 * (s[1] || 0.8));
  else return null;
  const mesh = new THREE.Mesh(geo, material);
  mesh.position.set(g.pos[0], g.pos[1], g.pos[2]);
  mesh.quaternion.copy(quatOf(g.quat));
  return mesh;
}

function material(rgba, opts = {}) {
  return new THREE.MeshLambertMaterial({ // cheap to shade: software WebGL draws it at frame rate
    color: new THREE.Color(rgba[0], rgba[1], rgba[2]),
    transparent: (opts.opacity ?? 1) < 1, opacity: opts.opacity ?? 1, wireframe: !!opts.wireframe,
    depthWrite: (opts.opacity ?? 1) >= 1,
  });
}

// A set of body groups for the scene's geoms of some parts: the live hand, a ghost hand, the objects.
function buildBodies(parts, opts = {}) {
  const groups = new Map();
  const fingerMats = new Map();
  for (const g of mmt.scene.geoms) {
    if (!parts(g)) continue;
    let grp = groups.get(g.body);
    if (!grp) {
      grp = new THREE.Group();
      const rest = mmt.scene.bodies[g.body].rest;
      grp.position.set(rest[0], rest[1], rest[2]);
      grp.quaternion.copy(quatOf(rest.slice(3)));
      groups.set(g.body, grp);
      scene3.add(grp);
    }
    const rgba = opts.rgba || g.rgba;
    const mat = material(rgba, opts);
    const mesh = geomMesh(g, mat);
    if (!mesh) continue;
    if (g.type === "plane") mesh.renderOrder = -1;
    grp.add(mesh);
    if (g.finger && !opts.rgba) {
      if (!fingerMats.has(g.finger)) fingerMats.set(g.finger, []);
      fingerMats.get(g.finger).push(mat);
    }
  }
  return { groups, fingerMats };
}

function placeBodies(groups, ids, poses) {
  ids.forEach((id, i) => {
    const grp = groups.get(id);
    if (!grp || !poses[i]) return;
    grp.position.set(poses[i][0], poses[i][1], poses[i][2]);
    grp.quaternion.copy(quatOf(poses[i].slice(3)));
  });
}

function placeObjects(objs, poses) {
  for (const [name, pose] of Object.entries(poses || {})) {
    const id = mmt.scene.object_bodies[name];
    const grp = objs.groups.get(id);
    if (!grp) continue;
    grp.position.set(pose[0], pose[1], pose[2]);
    grp.quaternion.copy(eulerQuat(pose.slice(3)));
  }
}

let hand, objects, remote, ghost, planLine;
const arrow = new THREE.ArrowHelper(new THREE.Vector3(0, 0, 1), new THREE.Vector3(), 0.05, 0xffd24a, 0.02, 0.012);
arrow.visible = false;
scene3.add(arrow);
const deviceDot = new THREE.Mesh(new THREE.SphereGeometry(0.006, 12, 8),
  new THREE.MeshBasicMaterial({ color: 0xff5a5a, transparent: true, opacity: 0.8, depthTest: false }));
deviceDot.visible = false;
scene3.add(deviceDot);
const tether = new THREE.Line(new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(), new THREE.Vector3()]),
  new THREE.LineBasicMaterial({ color: 0xff5a5a, depthTest: false }));
tether.visible = false;
scene3.add(tether);
const TOUCH = new THREE.Color(0xffd24a);

async function loadScene() {
  const s = await (await fetch("/console/scene")).json();
  mmt.scene = s;
  mmt.pose = s.hand_start.slice();
  objects = buildBodies((g) => g.part !== "hand");
  hand = buildBodies((g) => g.part === "hand");
  remote = buildBodies((g) => g.part !== "hand" && g.part !== "table",
    { rgba: [1.0, 0.78, 0.4, 1], wireframe: true, opacity: 0.55 });
  for (const grp of remote.groups.values()) grp.visible = false;
  ghost = buildBodies((g) => g.part === "hand", { rgba: [0.3, 0.95, 0.55, 1], opacity: 0.35 });
  for (const grp of ghost.groups.values()) grp.visible = false;
  placeObjects(objects, s.objects);
  showObjects(s.objects);
  // The hand where the device is until the station answers.
  for (const grp of hand.groups.values()) grp.visible = false;
}

function showObjects(poses) {
  const ul = $("objects");
  ul.replaceChildren();
  for (const [name, p] of Object.entries(poses || {})) {
    const li = document.createElement("li");
    li.dataset.object = name;
    li.dataset.x = p[0].toFixed(4); li.dataset.y = p[1].toFixed(4); li.dataset.z = p[2].toFixed(4);
    li.dataset.yaw = p[5].toFixed(4);
    li.textContent = `${name}: x ${p[0].toFixed(3)} y ${p[1].toFixed(3)} z ${p[2].toFixed(3)} yaw ${p[5].toFixed(2)}`;
    ul.appendChild(li);
  }
}

// ------------------------------------------------------------------------------------------------ input
// Directions in the table frame for the view-relative keys: right and depth lie in the horizontal plane
// (the camera's right vector and its viewing direction projected), up is the table's z.
function viewAxes() {
  const fwd = new THREE.Vector3();
  camera.getWorldDirection(fwd);
  fwd.z = 0;
  if (fwd.lengthSq() < 1e-6) fwd.set(0, 1, 0);
  fwd.normalize();
  const right = new THREE.Vector3(fwd.y, -fwd.x, 0);
  return { right, fwd, up: new THREE.Vector3(0, 0, 1) };
}

function handQuat(p) { return eulerQuat(p.slice(3)); }
function rpyOf(q, near) {
  const e = new THREE.Euler().setFromQuaternion(q, "ZYX");
  const out = [e.x, e.y, e.z];
  for (let i = 0; i < 3; i++) { // nearest to the previous angles: no jumps of 2π in the stream
    while (out[i] - near[i] > Math.PI) out[i] -= 2 * Math.PI;
    while (out[i] - near[i] < -Math.PI) out[i] += 2 * Math.PI;
  }
  return out;
}

// Move the commanded pose by a translation (table frame) and a rotation about the hand's own axes.
function moveBy(dp, drot) {
  const p = mmt.pose;
  p[0] += dp.x; p[1] += dp.y; p[2] += dp.z;
  p[2] = Math.max(-0.05, Math.min(0.8, p[2]));
  if (drot[0] || drot[1] || drot[2]) {
    const q = handQuat(p);
    const dq = new THREE.Quaternion().setFromEuler(new THREE.Euler(drot[0], drot[1], drot[2], "ZYX"));
    q.multiply(dq); // about the hand's axes
    const rpy = rpyOf(q, p.slice(3));
    p[3] = rpy[0]; p[4] = rpy[1]; p[5] = rpy[2];
  }
}

const gamepad = { active: false, axes: [0, 0, 0, 0], grip: null, roll: 0, pitch: 0 };
function pollGamepad() {
  const pads = navigator.getGamepads ? navigator.getGamepads() : [];
  const pad = pads && Array.from(pads).find((g) => g && g.connected);
  gamepad.active = !!pad;
  if (!pad) return;
  const dz = (v) => (Math.abs(v) < 0.12 ? 0 : v);
  gamepad.axes = [0, 1, 2, 3].map((i) => dz(pad.axes[i] || 0));
  const lt = pad.buttons[6] ? pad.buttons[6].value : 0, rt = pad.buttons[7] ? pad.buttons[7].value : 0;
  gamepad.grip = rt > 0.05 || lt > 0.05 ? rt : null;
  gamepad.roll = (pad.buttons[5]?.pressed ? 1 : 0) - (pad.buttons[4]?.pressed ? 1 : 0);
  gamepad.pitch = (pad.buttons[12]?.pressed ? 1 : 0) - (pad.buttons[13]?.pressed ? 1 : 0);
  gamepad.pad = pad;
}

// The keys' and the gamepad's velocity now: [vx, vy, vz] (m/s, table frame) and body rates (rad/s).
function heldVelocity() {
  const ax = viewAxes();
  const k = (a, b) => (keys.has(a) ? 1 : 0) - (keys.has(b) ? 1 : 0);
  const slow = keys.has("ShiftLeft") || keys.has("ShiftRight") ? SLOW : 1;
  let r = k("KeyD", "KeyA"), f = k("KeyW", "KeyS"), u = k("KeyR", "KeyF");
  let roll = k("KeyL", "KeyJ"), pitch = k("KeyI", "KeyK"), yaw = k("KeyU", "KeyO");
  if (gamepad.active) {
    r += gamepad.axes[0]; f -= gamepad.axes[1]; u -= gamepad.axes[3]; yaw -= gamepad.axes[2];
    roll += gamepad.roll; pitch += gamepad.pitch;
  }
  const v = new THREE.Vector3().addScaledVector(ax.right, r).addScaledVector(ax.fwd, f).addScaledVector(ax.up, u)
    .multiplyScalar(SPEED * slow);
  return { v, w: [roll * TURN * slow, pitch * TURN * slow, yaw * TURN * slow] };
}

let lastPump = performance.now() / 1000, lastSent = 0, lastMsg = "";
let vel = [0, 0, 0, 0, 0, 0];
// Integrate the held keys and the gamepad up to ``now`` (s), ramp the grip, and send the pose if it
// changed (or as a keep-alive). ``eventTime`` (ms, performance.now's clock) marks an input whose answer's
// drawing is timed.
function pump(now, eventTime) {
  const dt = Math.min(Math.max(now - lastPump, 0), 0.1);
  lastPump = now;
  const before = mmt.pose.slice();
  const { v, w } = heldVelocity();
  if (dt > 0) moveBy(v.clone().multiplyScalar(dt), w.map((x) => x * dt));
  if (gamepad.active && gamepad.grip !== null) mmt.gripTarget = gamepad.grip;
  const dg = GRIP_RATE * dt;
  mmt.grip = mmt.grip < mmt.gripTarget ? Math.min(mmt.gripTarget, mmt.grip + dg) : Math.max(mmt.gripTarget, mmt.grip - dg);
  vel = dt > 0 ? mmt.pose.map((x, i) => (x - before[i]) / dt) : [v.x, v.y, v.z, 0, 0, 0];
  if (dt === 0) vel = [v.x, v.y, v.z, ...w];
  send(now, eventTime);
}

function send(now, eventTime) {
  if (!socket || socket.readyState !== WebSocket.OPEN || !mmt.ready) return;
  const msg = JSON.stringify([mmt.pose.map((x) => +x.toFixed(6)), vel.map((x) => +x.toFixed(5)), +mmt.grip.toFixed(4)]);
  const same = msg === lastMsg && eventTime === undefined;
  if (same && now - lastSent < KEEPALIVE) return;
  lastMsg = msg;
  lastSent = now;
  if (!same) {
    mmt.inputId += 1; // a keep-alive repeats the input it keeps alive
    $("hand-pos").dataset.settled = "false"; // until the answer to this input is drawn
  }
  if (eventTime !== undefined) mmt.pendingInputs.push([mmt.inputId, eventTime, null]);
  socket.send(JSON.stringify({ type: "pose", id: mmt.inputId, pose: mmt.pose, vel, grip: mmt.grip }));
}

function typing(e) { return e.target && (e.target.tagName === "INPUT" || e.target.tagName === "SELECT"); }
const DRIVE = new Set(["KeyW", "KeyA", "KeyS", "KeyD", "KeyR", "KeyF", "KeyJ", "KeyL", "KeyI", "KeyK", "KeyU",
  "KeyO", "ShiftLeft", "ShiftRight"]);
// When an input happened, on performance.now's clock (an event's own stamp if it is on that clock).
function eventTime(e) {
  const now = performance.now();
  return e && Math.abs(now - e.timeStamp) < 1000 ? Math.min(e.timeStamp, now) : now;
}
window.addEventListener("keydown", (e) => {
  if (typing(e)) return;
  if (e.code === "Space") {
    e.preventDefault();
    if (!e.repeat) toggleGrip(eventTime(e));
    return;
  }
  if (e.code === "KeyH" && !e.repeat) { goHome(eventTime(e)); return; }
  if (!DRIVE.has(e.code)) return;
  e.preventDefault();
  if (keys.has(e.code)) return;
  const now = performance.now() / 1000;
  pump(now); // up to the press at the old velocity
  keys.add(e.code);
  pump(now, eventTime(e));
});
window.addEventListener("keyup", (e) => {
  if (!keys.has(e.code)) return;
  const now = performance.now() / 1000;
  pump(now);
  keys.delete(e.code);
  pump(now, eventTime(e));
});
window.addEventListener("blur", () => keys.clear());

function toggleGrip(t) {
  mmt.gripTarget = mmt.gripTarget > 0.5 ? 0 : 1;
  pump(performance.now() / 1000, t);
}
function goHome(t) {
  mmt.pose = mmt.scene.hand_start.slice();
  mmt.gripTarget = 0;
  pump(performance.now() / 1000, t);
}
$("grip").addEventListener("click", (e) => toggleGrip(eventTime(e)));
$("home").addEventListener("click", (e) => goHome(eventTime(e)));

// Mouse: Ctrl+drag moves the hand in the view plane (right and up on the screen), Ctrl+wheel along the
// depth, Alt+drag turns it (yaw from horizontal motion, pitch from vertical); plain drags orbit and pan.
let drag = null;
const canvas = renderer.domElement;
canvas.addEventListener("pointerdown", (e) => {
  if (!(e.ctrlKey || e.altKey) || e.button !== 0) return;
  drag = { x: e.clientX, y: e.clientY, rotate: e.altKey };
  controls.enabled = false;
  canvas.setPointerCapture(e.pointerId);
  e.preventDefault();
});
canvas.addEventListener("pointermove", (e) => {
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  drag.x = e.clientX; drag.y = e.clientY;
  const dist = camera.position.distanceTo(new THREE.Vector3(mmt.pose[0], mmt.pose[1], mmt.pose[2]));
  const perPixel = (2 * dist * Math.tan((camera.fov * Math.PI) / 360)) / host.clientHeight;
  if (drag.rotate) moveBy(new THREE.Vector3(), [0, dy * 0.01, -dx * 0.01]);
  else {
    const right = new THREE.Vector3().setFromMatrixColumn(camera.matrixWorld, 0);
    const up = new THREE.Vector3().setFromMatrixColumn(camera.matrixWorld, 1);
    moveBy(right.multiplyScalar(dx * perPixel).addScaledVector(up, -dy * perPixel), [0, 0, 0]);
  }
  pump(performance.now() / 1000, eventTime(e));
});
const endDrag = () => { drag = null; controls.enabled = true; };
canvas.addEventListener("pointerup", endDrag);
canvas.addEventListener("pointercancel", endDrag);
canvas.addEventListener("wheel", (e) => {
  if (!e.ctrlKey) return;
  e.preventDefault();
  e.stopImmediatePropagation();
  moveBy(viewAxes().fwd.multiplyScalar(-e.deltaY * 0.0002), [0, 0, 0]);
  pump(performance.now() / 1000, eventTime(e));
}, { passive: false, capture: true });

// ------------------------------------------------------------------------------------------------ device
let socket = null;
function connectDevice() {
  if (!token) { $("device-pill").textContent = "device: enter the station's token"; return; }
  if (socket && socket.readyState <= WebSocket.OPEN) return;
  socket = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/console/device`);
  socket.onopen = () => socket.send(JSON.stringify({ type: "hello", token }));
  socket.onmessage = (e) => {
    const m = JSON.parse(e.data);
    if (m.type === "ready") {
      mmt.ready = true;
      document.body.dataset.device = "open";
      $("device-pill").textContent = `device: console at ${m.rate.toFixed(0)} Hz`;
      pump(performance.now() / 1000);
    } else if (m.type === "force") {
      onAnswer(m);
    } else if (m.type === "refused") {
      document.body.dataset.device = "refused";
      $("device-pill").textContent = `device: refused (${m.error})`;
    } else if (m.type === "taken") {
      $("device-pill").textContent = "device: another console drives the hand";
    } else if (m.type === "error") {
      say(m.error);
    }
  };
  socket.onclose = () => {
    mmt.ready = false;
    if (document.body.dataset.device !== "refused") {
      document.body.dataset.device = "closed";
      $("device-pill").textContent = "device: reconnecting…";
      setTimeout(connectDevice, 1000);
    }
  };
}

function onAnswer(m) {
  mmt.answer = m;
  mmt.answers += 1;
  mmt.answerArrived = performance.now();
  for (const p of mmt.pendingInputs) if (p[0] <= m.input && p[2] === null) p[2] = mmt.answerArrived;
}

// Draw the latest answer: the virtual hand's bodies, the touching fingers, the force, the device inside.
function drawAnswer() {
  const m = mmt.answer;
  if (!m || !hand) return;
  placeBodies(hand.groups, mmt.scene.hand_bodies, m.bodies);
  for (const grp of hand.groups.values()) grp.visible = true;
  const touching = new Set(m.touching);
  for (const [finger, mats] of hand.fingerMats) {
    for (const mat of mats) mat.emissive = touching.has(finger) ? TOUCH.clone().multiplyScalar(m.grasping ? 0.35 : 0.6) : new THREE.Color(0);
  }
  const f = new THREE.Vector3(...m.force), mag = f.length();
  const proxy = new THREE.Vector3(...m.proxy);
  if (mag > 1e-3) {
    arrow.position.copy(proxy);
    arrow.setDirection(f.clone().normalize());
    arrow.setLength(Math.max(0.02, 0.01 * mag), 0.015, 0.01);
    arrow.visible = true;
  } else arrow.visible = false;
  const dev = new THREE.Vector3(m.device[0], m.device[1], m.device[2]);
  const inside = m.contact && m.depth > 5e-4;
  deviceDot.visible = tether.visible = inside;
  if (inside) {
    deviceDot.position.copy(dev);
    tether.geometry.setFromPoints([proxy, dev]);
  }
  const pos = $("hand-pos");
  const p = m.proxy;
  pos.dataset.x = p[0].toFixed(4); pos.dataset.y = p[1].toFixed(4); pos.dataset.z = p[2].toFixed(4);
  pos.dataset.yaw = m.device[5].toFixed(4); pos.dataset.grip = m.grip.toFixed(3);
  pos.dataset.seq = String(m.seq);
  pos.dataset.input = String(m.input);
  // The picture is up to date: it shows the answer to the newest input, no key is held, the grip is still.
  pos.dataset.settled = String(m.input === mmt.inputId && keys.size === 0 && mmt.grip === mmt.gripTarget && !m.replaying);
  pos.textContent = `hand x ${p[0].toFixed(3)} y ${p[1].toFixed(3)} z ${p[2].toFixed(3)} m · yaw ${m.device[5].toFixed(2)}`
    + ` · grip ${m.grip.toFixed(2)}${m.replaying ? " · replaying" : ""}`;
  const fe = $("force");
  fe.dataset.force = mag.toFixed(3);
  fe.dataset.contact = String(m.contact);
  fe.classList.toggle("contact", m.contact);
  fe.textContent = `force ${mag.toFixed(2)} N` + (m.contact ? ` · in contact ${(m.depth * 1000).toFixed(1)} mm deep` : "")
    + (m.touching.length ? ` · touching: ${m.touching.join(", ")}` : "") + (m.grasping ? " · holding" : "")
    + ` · loop ${m.latency_ms.toFixed(2)} ms`;
  rumble(mag);
}

let lastRumble = 0;
function rumble(mag) {
  const pad = gamepad.pad;
  if (!pad || !pad.vibrationActuator || mag < 0.5) return;
  const now = performance.now();
  if (now - lastRumble < 60) return;
  lastRumble = now;
  pad.vibrationActuator.playEffect("dual-rumble", { duration: 60, strongMagnitude: Math.min(1, mag / 12), weakMagnitude: 0 })
    .catch(() => {});
}

// ------------------------------------------------------------------------------------------------ loop
// Answers are drawn at the animation frame. (Drawing the answer to a new input the moment it arrives,
// between frames, was tried: it moves the drawing earlier but, as far as we know Chromium's pipeline, not
// the picture on the screen, which a WebGL canvas reaches with the next frame's commit; waiting there for
// the drawing to finish also made the frames three times slower, bench/console.py.)
let drawnAnswer = 0, lastFrame = null;
function draw() {
  if (mmt.answer && mmt.answers !== drawnAnswer) {
    drawnAnswer = mmt.answers;
    drawAnswer();
  }
  const r0 = performance.now();
  renderer.render(scene3, camera);
  mmt.renderMs = (mmt.renderMs || 0) * 0.8 + 0.2 * (performance.now() - r0);
  adaptResolution();
  // Inputs whose answer is in this frame's picture: input → drawn latency.
  const answered = mmt.answer ? mmt.answer.input : -1;
  const now = performance.now();
  while (answered >= 0 && mmt.pendingInputs.length && mmt.pendingInputs[0][0] <= answered) {
    const [, at, arrived] = mmt.pendingInputs.shift();
    mmt.latencies.push(now - at);
    mmt.arrivals.push((arrived ?? now) - at);
    if (mmt.latencies.length > 5000) { mmt.latencies.shift(); mmt.arrivals.shift(); }
  }
}

function frame(t) {
  requestAnimationFrame(frame);
  if (lastFrame !== null) {
    mmt.frameGaps.push(t - lastFrame); // ms between frames: how long an answer may wait to be drawn
    if (mmt.frameGaps.length > 5000) mmt.frameGaps.shift();
  }
  lastFrame = t;
  pollGamepad();
  pump(performance.now() / 1000);
  controls.update();
  draw();
  mmt.frames += 1;
  document.body.dataset.frames = String(mmt.frames);
}

// A software-rendered WebGL (no GPU, as in a headless browser) is bound by the pixels it fills: while a
// picture takes more than 8 ms to draw or frames come more than 40 ms apart (over the last second), draw
// fewer pixels (down to an eighth of them), so the answer is shown soon. Checked at every draw, also the
// ones between frames: a slow picture must not keep the next frame from coming.
let adaptFrom = null, adaptFrames = 0;
function adaptResolution() {
  const now = performance.now();
  if (adaptFrom === null) { adaptFrom = now; adaptFrames = mmt.frames; return; }
  if (now - adaptFrom < 1000) return;
  const frames = mmt.frames - adaptFrames;
  const interval = frames > 0 ? (now - adaptFrom) / frames : now - adaptFrom;
  adaptFrom = now; adaptFrames = mmt.frames;
  mmt.frameMs = interval;
  if ((interval > 40 || mmt.renderMs > 8) && pixelRatio > 0.35) {
    pixelRatio = Math.max(0.35, pixelRatio * 0.7);
    renderer.setPixelRatio(pixelRatio);
    renderer.setSize(host.clientWidth, host.clientHeight);
  }
  mmt.pixelRatio = pixelRatio;
}
mmt.pixelRatio = pixelRatio;

// ------------------------------------------------------------------------------------------------ panel
function say(text) { $("message").textContent = text; }
async function post(path, body) {
  const r = await fetch(path, {
    method: "POST",
    headers: { "Content-Type": "application/json", Authorization: `Bearer ${token}` },
    body: JSON.stringify(body || {}),
  });
  const data = await r.json().catch(() => ({}));
  if (!r.ok) throw new Error(typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail || r.status));
  return data;
}

let recording = false, kept = null;
$("record").addEventListener("click", async () => {
  try {
    const obj = $("object").value;
    const r = await post("/console/record", { action: recording ? "stop" : "start", object: obj });
    showRecording(r);
    say(recording ? `recording the ${obj}` : `kept ${r.kept.samples} samples (${r.kept.duration_s.toFixed(1)} s): replay or submit`);
  } catch (err) { say(`record: ${err.message}`); }
});
$("replay").addEventListener("click", async () => {
  try {
    const r = await post("/console/replay");
    say(`replaying ${r.duration_s.toFixed(1)} s over the local model`);
  } catch (err) { say(`replay: ${err.message}`); }
});
$("submit").addEventListener("click", async () => {
  try {
    const r = await post("/console/submit", { task: $("task").value, learner: $("learner").value });
    document.body.dataset.submitted = r.job_id;
    say(`submitted: job ${r.job_id.slice(0, 8)} (${r.task} of the ${r.object_kind}, ${r.samples} samples)`);
  } catch (err) { say(`submit: ${err.message}`); }
});

function showRecording(r) {
  recording = !!r.recording;
  kept = r.kept;
  const b = $("record");
  b.textContent = recording ? "■ Stop" : "● Record";
  b.classList.toggle("active", recording);
  $("replay").disabled = recording || !kept || r.replaying;
  $("submit").disabled = recording || !kept;
  document.body.dataset.recording = String(recording);
  $("rec-status").textContent = recording
    ? `● recording the ${r.object}: ${r.samples} samples, ${r.duration_s.toFixed(1)} s`
    : kept ? `kept: the ${kept.object}, ${kept.samples} samples, ${kept.duration_s.toFixed(1)} s${r.replaying ? " · replaying" : ""}` : "not recording";
}

async function loadTasks() {
  const t = await (await fetch("/console/tasks")).json();
  const fill = (sel, items, value) => {
    sel.replaceChildren();
    for (const it of items) {
      const o = document.createElement("option");
      o.value = it.name; o.textContent = it.label || it.name;
      if (it.disabled) { o.disabled = true; o.title = "not yet sent from one demonstration"; }
      sel.appendChild(o);
    }
    sel.value = value;
  };
  fill($("task"), t.tasks.map((x) => ({ ...x, disabled: !t.submittable.includes(x.name) })), t.default_task);
  fill($("learner"), t.learners, t.default_learner);
  fill($("object"), t.objects.map((n) => ({ name: n })), "box");
}

// ------------------------------------------------------------------------------------------------ story
function fmtAge(s) {
  if (s === null || s === undefined) return "—";
  return s < 1 ? `${Math.round(s * 1000)} ms` : s < 120 ? `${s.toFixed(1)} s` : `${(s / 60).toFixed(1)} min`;
}
function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
}
function scalar(v) { return v === null || ["string", "number", "boolean"].includes(typeof v); }
function show(v) { return typeof v === "number" ? (Number.isInteger(v) ? String(v) : v.toFixed(3)) : String(v); }
const QUIET = new Set(["type", "job_id", "seq", "sent_at", "state", "dmp"]);

// One job's story, from whatever the job view carries: its states as they arrived (with how late), the
// latest status's fields, and its steps or attempts when it has them.
function renderJob(job) {
  const status = job.status || {}, result = job.result || {};
  const div = el("div", { class: "job", "data-job-id": job.job_id, "data-state": job.state });
  const head = el("div", { class: "head" });
  head.appendChild(el("span", { title: job.job_id }, job.job_id.slice(0, 8)));
  head.appendChild(el("span", { class: `state ${job.state}` }, job.state));
  const meta = job.meta || {};
  head.appendChild(el("span", { class: "dim" }, `${meta.task_kind || meta.task || "grasp"} · ${meta.object_kind || "?"} · ${meta.source || ""}`));
  div.appendChild(head);
  const story = el("ol", { class: "story" });
  story.appendChild(el("li", {}, `sent ${fmtAge(job.sent_at ? job.sent_at - job.created_at : null)} after recording`));
  for (const v of job.views || []) {
    const late = v.sent_at ? v.received_at - v.sent_at : null;
    story.appendChild(el("li", { "data-state": v.state },
      `${v.state} — arrived +${fmtAge(v.received_at - job.created_at)}${late !== null ? `, ${fmtAge(late)} after the avatar said it` : ""}`));
  }
  div.appendChild(story);
  const fields = Object.entries({ ...status, ...result }).filter(([k, v]) => !QUIET.has(k) && scalar(v) && v !== null)
    .map(([k, v]) => `${k} ${show(v)}`);
  if (fields.length) div.appendChild(el("div", { class: "fields" }, fields.join(" · ")));
  for (const name of ["step", "steps", "attempts"]) {
    const v = status[name] ?? result[name];
    if (v === undefined || v === null) continue;
    const items = Array.isArray(v) ? v : [v];
    const ul = el("ul", { class: "story", "data-part": name });
    ul.appendChild(el("li", { class: "dim" }, name));
    for (const it of items) ul.appendChild(el("li", {}, scalar(it) ? show(it)
      : Object.entries(it).filter(([, x]) => scalar(x)).map(([k, x]) => `${k} ${show(x)}`).join(" · ")));
    div.appendChild(ul);
  }
  div.addEventListener("click", () => showPlan(job.job_id));
  return div;
}

const finalSeen = new Set();
function renderJobs(jobs) {
  const box = $("jobs");
  box.replaceChildren();
  if (!jobs.length) { box.appendChild(el("div", { class: "empty" }, "no jobs yet")); return; }
  for (const job of jobs) {
    const seen = (mmt.history[job.job_id] ||= []);
    if (seen[seen.length - 1] !== job.state) seen.push(job.state);
    const div = renderJob(job);
    div.dataset.history = seen.join(" ");
    box.appendChild(div);
    if (FINAL.has(job.state) && !finalSeen.has(job.job_id)) {
      finalSeen.add(job.job_id);
      if (job === jobs[0]) showPlan(job.job_id); // the grasp picture of the newest job, as it ends
    }
  }
}
mmt.history = {};

// The ghost of a job's plan (its DMP moved to where the avatar reported the object) and, at its end, the
// hand closed on the object: the grasp picture.
async function showPlan(jobId) {
  try {
    const r = await fetch(`/console/plan/${jobId}`);
    if (!r.ok) return;
    const p = await r.json();
    if (planLine) scene3.remove(planLine);
    planLine = new THREE.Line(new THREE.BufferGeometry().setFromPoints(p.path.map((q) => new THREE.Vector3(...q))),
      new THREE.LineDashedMaterial({ color: 0x4cf08a, dashSize: 0.01, gapSize: 0.006 }));
    planLine.computeLineDistances();
    scene3.add(planLine);
    placeBodies(ghost.groups, mmt.scene.hand_bodies, p.bodies);
    for (const grp of ghost.groups.values()) grp.visible = true;
    mmt.planFor = jobId;
    document.body.dataset.plan = jobId;
    document.body.dataset.planFinal = String(p.final);
    $("plan-caption").textContent = `${p.final ? "grasp picture" : "plan"} of job ${jobId.slice(0, 8)}: ${p.state}`
      + (p.fingers !== null && p.fingers !== undefined ? ` · ${p.fingers} fingers` : "")
      + (p.lifted ? " · lifted" : "") + (p.learned ? " · learned" : " · the demonstration's DMP");
  } catch (err) { mmt.errors.push(String(err)); }
}

function onState(s) {
  document.body.dataset.connected = "true";
  const link = $("link");
  link.dataset.reachable = String(s.link.reachable);
  link.textContent = `link: ${s.link.reachable ? "up" : "unreachable"} · one way ${fmtAge(s.link.expected_delay_s)}`;
  const dev = s.device;
  const lat = dev && dev.latency, loop = dev && dev.loop;
  $("haptics").textContent = lat && lat.count
    ? `haptics (${loop ? loop.mode : "?"}): p50 ${lat.p50_ms.toFixed(2)} ms · p99 ${lat.p99_ms.toFixed(2)} ms`
    : "haptics: no poses yet";
  const w = s.world;
  const age = $("world-age");
  if (w.world_seq === null) {
    age.textContent = "world: no report yet (the scene's default poses)";
    age.dataset.age = "";
  } else {
    age.textContent = `world as last reported: #${w.world_seq}, ${fmtAge(w.report_age_s)} old (wireframe)`;
    age.dataset.age = String(w.report_age_s);
    placeObjects(remote, w.objects);
    for (const grp of remote.groups.values()) grp.visible = true;
  }
  if (dev && dev.objects === undefined && s.world) {
    // the local model's objects are those of the haptic scene (they hold still while recording)
  }
  showRecording(s.recording);
  renderJobs(s.jobs);
  mmt.jobs = s.jobs;
}

async function refreshObjects() {
  const s = await (await fetch("/console/scene")).json();
  placeObjects(objects, s.objects);
  showObjects(s.objects);
}

function connectEvents() {
  const es = new EventSource("/console/events?hz=5");
  es.addEventListener("state", (e) => onState(JSON.parse(e.data)));
  es.onerror = () => { document.body.dataset.connected = "false"; };
}

// ------------------------------------------------------------------------------------------------ start
window.addEventListener("error", (e) => mmt.errors.push(String(e.message)));
async function start() {
  const fromHash = new URLSearchParams(location.hash.slice(1)).get("token");
  token = fromHash || sessionStorage.getItem("mmt-token") || "";
  if (fromHash) { sessionStorage.setItem("mmt-token", fromHash); history.replaceState(null, "", location.pathname); }
  $("token").value = token;
  $("token").addEventListener("change", () => {
    token = $("token").value.trim();
    sessionStorage.setItem("mmt-token", token);
    document.body.dataset.device = "closed";
    if (socket) socket.close(); else connectDevice();
  });
  await loadScene();
  await loadTasks();
  connectEvents();
  connectDevice();
  setInterval(refreshObjects, 2000);
  requestAnimationFrame(frame);
  document.body.dataset.ready = "true";
  canvas.focus();
}
start().catch((err) => { mmt.errors.push(String(err)); say(`console: ${err.message}`); });
