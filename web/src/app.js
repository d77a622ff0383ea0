// teleop-rt WebXR operator page (docs/webxr.md).
//
// * Connects to `teleop serve`'s WebSocket (/ws, with the page's own `token`
//   query parameter passed through) and shows the robot's live state: its
//   collision spheres, the tip and target frames and the obstacle primitives.
// * "Enter VR" starts an 'immersive-vr' session in 'local-floor' and streams
//   the right controller's grip pose and buttons every XR frame (<= 90 Hz).
// * `?emulate=1` installs the iwer emulated headset (Meta Quest 3) first and
//   exposes it as `window.__xrDevice`; `window.__teleop` exposes the link's
//   state for tests.
//
// Frames: the robot/world frame is z-up (metres); WebXR and three.js are y-up.
// Everything in the robot frame lives under `robotRoot`. On the desktop view
// robotRoot is the robot frame rotated -90 deg about x (robot base at the
// origin); in VR it is placed by the inverse of the server's calibration
// `robot_T_vr`, so the arm appears where the hand maps to.

const params = new URLSearchParams(location.search);
const EMULATE = params.get('emulate') === '1';
const TOKEN = params.get('token');

const teleop = {
  connected: false,
  lastHello: null,
  lastState: null,
  statesReceived: 0,
  supervisorSeen: [],
  sent: 0,
  lastSent: null,
  maxSendGapMs: 0, // the longest interval between two VR messages (a test may reset it)
  xrActive: false,
  emulated: false,
  rejected: [],
  refused: [],
  errors: [],
  renderer: null,
};
window.__teleop = teleop;

function noteError(msg) {
  teleop.errors.push(String(msg));
  if (teleop.errors.length > 20) teleop.errors.shift();
  setMessage(String(msg), 'bad');
}

// --- emulation (before three.js creates its WebGL context) -----------------
if (EMULATE) {
  try {
    const { XRDevice, metaQuest3 } = await import('iwer');
    const device = new XRDevice(metaQuest3);
    device.installRuntime({ forceInstall: true });
    window.__xrDevice = device;
    teleop.emulated = true;
  } catch (e) {
    noteError(`emulation unavailable: ${e}`);
  }
}

const THREE = await import('three');
const { OrbitControls } = await import('three/addons/controls/OrbitControls.js');

// --- HUD --------------------------------------------------------------------
const $ = (id) => document.getElementById(id);
function setText(id, text, cls) {
  const el = $(id);
  if (!el) return;
  if (el.textContent !== text) el.textContent = text;
  if (el.className !== (cls || '')) el.className = cls || '';
}
function setMessage(text, cls) { setText('hud-message', text, cls); }
const fmt = (v) => v.map((x) => x.toFixed(3)).join(', ');

// --- scene ------------------------------------------------------------------
export const ROBOT_COLOR = 0xff7f2a;
const OBSTACLE_COLOR = 0x3fa7ff;
const PLANE_COLOR = 0x8fa8bf;

// No MSAA under emulation: the emulated headset renders in software
// (SwiftShader in headless Chromium), where it costs most of the frame.
const renderer = new THREE.WebGLRenderer({ antialias: !EMULATE });
renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
renderer.setSize(window.innerWidth, window.innerHeight);
renderer.xr.enabled = true;
renderer.xr.setReferenceSpaceType('local-floor');
document.body.appendChild(renderer.domElement);
teleop.renderer = renderer;

const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1b1e23);
scene.add(new THREE.HemisphereLight(0xffffff, 0x404040, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.4);
sun.position.set(2, 4, 3);
scene.add(sun);
const grid = new THREE.GridHelper(4, 40, 0x555a63, 0x33373e);
scene.add(grid);

const camera = new THREE.PerspectiveCamera(50, window.innerWidth / window.innerHeight, 0.02, 50);
camera.position.set(1.26, 1.05, 1.52); // the robot right of the HUD
const controls = new OrbitControls(camera, renderer.domElement);
controls.target.set(0.06, 0.35, 0.17);
controls.update();

// robot frame (z-up) -> three.js (y-up)
const DESKTOP_ROBOT_MATRIX = new THREE.Matrix4().makeRotationX(-Math.PI / 2);
const robotRoot = new THREE.Group();
robotRoot.matrixAutoUpdate = false;
robotRoot.matrix.copy(DESKTOP_ROBOT_MATRIX);
scene.add(robotRoot);
const vrTRobot = DESKTOP_ROBOT_MATRIX.clone(); // updated from hello.robot_T_vr

const MAX_SPHERES = 64; // rt-core's capacity
const robotMaterial = new THREE.MeshLambertMaterial({ color: ROBOT_COLOR, emissive: ROBOT_COLOR, emissiveIntensity: 0.35 });
const robotSpheres = new THREE.InstancedMesh(new THREE.SphereGeometry(1, 24, 16), robotMaterial, MAX_SPHERES);
robotSpheres.count = 0;
robotSpheres.frustumCulled = false;
robotRoot.add(robotSpheres);

const tipFrame = new THREE.AxesHelper(0.12);
tipFrame.visible = false;
robotRoot.add(tipFrame);
const targetFrame = new THREE.Group();
targetFrame.add(new THREE.AxesHelper(0.08));
targetFrame.add(new THREE.Mesh(new THREE.SphereGeometry(0.012, 12, 8),
  new THREE.MeshBasicMaterial({ color: 0xffffff, wireframe: true })));
targetFrame.visible = false;
robotRoot.add(targetFrame);

const obstacleGroup = new THREE.Group();
robotRoot.add(obstacleGroup);
const obstacleMaterial = new THREE.MeshLambertMaterial({ color: OBSTACLE_COLOR, transparent: true, opacity: 0.4, depthWrite: false });
const planeMaterial = new THREE.MeshBasicMaterial({ color: PLANE_COLOR, transparent: true, opacity: 0.12, side: THREE.DoubleSide, depthWrite: false });
let obstacleKey = '';

// the controller's grip pose (world = the XR reference space), VR only
const controllerMarker = new THREE.AxesHelper(0.06);
controllerMarker.visible = false;
scene.add(controllerMarker);

const vec = (a) => new THREE.Vector3(a[0], a[1], a[2]);
const quat = (q) => new THREE.Quaternion(q[0], q[1], q[2], q[3]);
const finite = (a, n) => Array.isArray(a) && a.length === n && a.every(Number.isFinite);

function setPose(obj, pose) {
  if (!pose || !finite(pose.position, 3) || !finite(pose.quaternion_xyzw, 4)) { obj.visible = false; return; }
  obj.position.copy(vec(pose.position));
  obj.quaternion.copy(quat(pose.quaternion_xyzw).normalize());
  obj.visible = true;
}

const tmpM = new THREE.Matrix4();
const tmpQ = new THREE.Quaternion();
const tmpS = new THREE.Vector3();
const tmpP = new THREE.Vector3();
function updateRobot(spheres) {
  let n = 0;
  if (Array.isArray(spheres)) {
    for (const s of spheres) {
      if (n >= MAX_SPHERES) break;
      if (!finite(s, 4) || !(s[3] > 0)) continue;
      tmpP.set(s[0], s[1], s[2]);
      tmpS.setScalar(s[3]);
      tmpM.compose(tmpP, tmpQ.identity(), tmpS);
      robotSpheres.setMatrixAt(n++, tmpM);
    }
  }
  robotSpheres.count = n;
  robotSpheres.instanceMatrix.needsUpdate = true;
}

function disposeGroup(g) {
  for (const c of [...g.children]) {
    g.remove(c);
    c.geometry?.dispose();
  }
}

function obstacleMesh(o) {
  const Y = new THREE.Vector3(0, 1, 0);
  const Z = new THREE.Vector3(0, 0, 1);
  switch (o.kind) {
    case 'sphere': {
      if (!finite(o.center, 3) || !(o.radius > 0)) return null;
      const m = new THREE.Mesh(new THREE.SphereGeometry(o.radius, 24, 16), obstacleMaterial);
      m.position.copy(vec(o.center));
      return m;
    }
    case 'capsule': {
      if (!finite(o.a, 3) || !finite(o.b, 3) || !(o.radius > 0)) return null;
      const a = vec(o.a); const b = vec(o.b);
      const axis = b.clone().sub(a);
      const len = axis.length();
      const m = new THREE.Mesh(new THREE.CapsuleGeometry(o.radius, len, 6, 16), obstacleMaterial);
      m.position.copy(a.clone().add(b).multiplyScalar(0.5));
      if (len > 1e-9) m.quaternion.setFromUnitVectors(Y, axis.normalize());
      return m;
    }
    case 'box': {
      if (!finite(o.center, 3) || !finite(o.half_extents, 3)) return null;
      const [hx, hy, hz] = o.half_extents;
      const m = new THREE.Mesh(new THREE.BoxGeometry(2 * hx, 2 * hy, 2 * hz), obstacleMaterial);
      m.position.copy(vec(o.center));
      if (finite(o.quaternion_xyzw, 4)) m.quaternion.copy(quat(o.quaternion_xyzw).normalize());
      return m;
    }
    case 'halfspace': {
      const d = Number.isFinite(o.offset_m) ? o.offset_m : o.offset;
      if (!finite(o.normal, 3) || !Number.isFinite(d)) return null;
      const n = vec(o.normal);
      const len = n.length();
      if (len < 1e-9) return null;
      n.divideScalar(len);
      // the boundary plane n.x = d, drawn as a 2 m square around the base
      const m = new THREE.Mesh(new THREE.PlaneGeometry(2, 2), planeMaterial);
      m.position.copy(n.clone().multiplyScalar(d / len));
      m.quaternion.setFromUnitVectors(Z, n);
      return m;
    }
    default:
      return null;
  }
}

function updateObstacles(obstacles) {
  const key = JSON.stringify(obstacles || []);
  if (key === obstacleKey) return;
  obstacleKey = key;
  disposeGroup(obstacleGroup);
  for (const o of obstacles || []) {
    const m = obstacleMesh(o);
    if (m) obstacleGroup.add(m);
  }
}

function poseMatrix(pose) {
  return new THREE.Matrix4().compose(vec(pose.position), quat(pose.quaternion_xyzw).normalize(), new THREE.Vector3(1, 1, 1));
}

// --- the link -----------------------------------------------------------------
let ws = null;
let retryMs = 500;
let seq = 0;

function wsUrl() {
  const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
  return `${proto}//${location.host}/ws${TOKEN ? `?token=${encodeURIComponent(TOKEN)}` : ''}`;
}

function connect() {
  setText('hud-link', 'connecting', 'warn');
  const sock = new WebSocket(wsUrl());
  ws = sock;
  sock.onopen = () => {
    teleop.connected = true;
    retryMs = 500;
    setText('hud-link', 'connected', 'ok');
  };
  // Keep-alive: the server closes a WebSocket silent for 10 s (a page that
  // only watches, outside VR, sends nothing else).
  const keepalive = setInterval(() => {
    if (sock.readyState === WebSocket.OPEN) sock.send('{"type":"ping"}');
  }, 2000);
  sock.addEventListener('close', () => clearInterval(keepalive));
  sock.onmessage = (ev) => {
    let m;
    try { m = JSON.parse(ev.data); } catch { return; }
    onMessage(m);
  };
  sock.onclose = () => {
    if (ws !== sock) return;
    teleop.connected = false;
    ws = null;
    setText('hud-link', `disconnected, retrying in ${(retryMs / 1000).toFixed(1)} s`, 'bad');
    setTimeout(connect, retryMs);
    retryMs = Math.min(retryMs * 2, 5000);
  };
  sock.onerror = () => {};
}

function controlClass(c) { return c === 'yours' ? 'ok' : c === 'taken' ? 'bad' : 'warn'; }
const SUPERVISOR_CLASS = { tracking: 'ok', idle: 'warn', hold: 'warn', safe_posture: 'bad', fault: 'bad' };

function onMessage(m) {
  switch (m.type) {
    case 'hello': {
      teleop.lastHello = m;
      setText('hud-mapping', `${m.mapping ?? '?'} (${m.robot ?? '?'})`);
      setText('hud-control', m.control ?? '?', controlClass(m.control));
      if (m.control === 'taken') setMessage('another operator holds control', 'warn');
      const p = m.robot_T_vr;
      if (p && finite(p.position, 3) && finite(p.quaternion_xyzw, 4)) {
        vrTRobot.copy(poseMatrix(p)).invert();
        if (teleop.xrActive) robotRoot.matrix.copy(vrTRobot);
      }
      break;
    }
    case 'state': {
      teleop.lastState = m;
      teleop.statesReceived++;
      const seen = teleop.supervisorSeen;
      if (seen[seen.length - 1] !== m.supervisor) { seen.push(m.supervisor); if (seen.length > 50) seen.shift(); }
      updateRobot(m.spheres);
      updateObstacles(m.obstacles);
      setPose(tipFrame, m.tip);
      setPose(targetFrame, m.target);
      setText('hud-supervisor', m.supervisor ?? '?', SUPERVISOR_CLASS[m.supervisor] || '');
      setText('hud-control', m.control ?? '?', controlClass(m.control));
      setText('hud-gripper', m.gripper_closed ? 'closed' : 'open');
      if (m.tip && finite(m.tip.position, 3)) setText('hud-tip', fmt(m.tip.position));
      if (m.counters && typeof m.counters === 'object') {
        const nz = Object.entries(m.counters).filter(([, v]) => v !== 0).map(([k, v]) => `${k} ${v}`);
        setText('hud-counters', nz.length ? nz.join(' · ') : 'all zero');
      }
      break;
    }
    case 'refused':
      teleop.refused.push(m.reason);
      if (teleop.refused.length > 20) teleop.refused.shift();
      setMessage(`refused: ${m.reason}`, 'warn');
      break;
    case 'rejected':
      teleop.rejected.push(m.reason);
      if (teleop.rejected.length > 20) teleop.rejected.shift();
      setMessage(`rejected: ${m.reason}`, 'bad');
      break;
    default:
      break;
  }
}

function send(obj) {
  if (!ws || ws.readyState !== WebSocket.OPEN) return false;
  ws.send(JSON.stringify(obj));
  return true;
}

$('release').addEventListener('click', () => { send({ type: 'release' }); setMessage('control released'); });

// --- XR ---------------------------------------------------------------------
// Button thresholds with hysteresis (an analog trigger hovering at a threshold
// must not toggle the gripper repeatedly; the server toggles on each press).
const held = { deadman: false, clutch: false, gripper: false };
function analog(btn, was, on, off) {
  if (!btn) return false;
  const v = Number.isFinite(btn.value) ? btn.value : (btn.pressed ? 1 : 0);
  return was ? (btn.pressed && v >= off) : (btn.pressed && v >= on);
}

const MIN_SEND_INTERVAL_MS = 1000 / 90 - 1; // at most ~90 Hz
let lastSendAt = -Infinity;

function streamController(frame) {
  const refSpace = renderer.xr.getReferenceSpace();
  if (!refSpace) return;
  let src = null;
  for (const s of frame.session.inputSources) {
    if (s.handedness === 'right' && s.gripSpace) { src = s; break; }
  }
  if (!src) { controllerMarker.visible = false; return; }
  const pose = frame.getPose(src.gripSpace, refSpace);
  if (!pose) { controllerMarker.visible = false; return; } // tracking lost: send nothing, the server holds
  const p = pose.transform.position;
  const o = pose.transform.orientation;
  const position = [p.x, p.y, p.z];
  let q = [o.x, o.y, o.z, o.w];
  const n = Math.hypot(...q);
  if (!position.every(Number.isFinite) || !q.every(Number.isFinite) || !(n > 1e-6)) return;
  q = q.map((c) => c / n);
  controllerMarker.position.set(...position);
  controllerMarker.quaternion.set(...q);
  controllerMarker.visible = true;

  const b = src.gamepad ? src.gamepad.buttons : [];
  held.gripper = analog(b[0], held.gripper, 0.6, 0.3); // trigger
  held.deadman = analog(b[1], held.deadman, 0.5, 0.3); // squeeze
  held.clutch = !!(b[4] && b[4].pressed); // A
  setText('hud-buttons', `deadman ${held.deadman ? 'ON' : 'off'} · clutch ${held.clutch ? 'ON' : 'off'} · trigger ${held.gripper ? 'ON' : 'off'}`,
    held.deadman && !held.clutch ? 'ok' : '');

  const now = performance.now();
  if (now - lastSendAt < MIN_SEND_INTERVAL_MS) return;
  const msg = {
    seq: seq + 1,
    stamp_ns: Math.round(now * 1e6),
    controller: 'right',
    pose: { position, quaternion_xyzw: q },
    buttons: { deadman: held.deadman, clutch: held.clutch, gripper: held.gripper },
  };
  if (send(msg)) {
    if (Number.isFinite(lastSendAt)) teleop.maxSendGapMs = Math.max(teleop.maxSendGapMs, now - lastSendAt);
    seq = msg.seq;
    lastSendAt = now;
    teleop.sent++;
    teleop.lastSent = msg;
    if (teleop.sent % 10 === 0) setText('hud-sent', String(teleop.sent));
  }
}

let session = null;
const enterButton = $('enter-vr');

async function setupXR() {
  if (!navigator.xr) {
    enterButton.textContent = 'VR not available';
    setMessage(window.isSecureContext ? 'WebXR is not available in this browser' : 'WebXR needs a secure context (https or localhost)', 'warn');
    return;
  }
  let ok = false;
  try { ok = await navigator.xr.isSessionSupported('immersive-vr'); } catch (e) { noteError(e); }
  if (!ok) { enterButton.textContent = 'VR not supported'; return; }
  enterButton.disabled = false;
  enterButton.addEventListener('click', async () => {
    if (session) { await session.end(); return; }
    enterButton.disabled = true;
    try {
      const s = await navigator.xr.requestSession('immersive-vr', { requiredFeatures: ['local-floor'] });
      s.addEventListener('end', onSessionEnd);
      await renderer.xr.setSession(s);
      session = s;
      teleop.xrActive = true;
      robotRoot.matrix.copy(vrTRobot);
      enterButton.textContent = 'Exit VR';
      setMessage('');
    } catch (e) {
      noteError(`could not start VR: ${e}`);
    } finally {
      enterButton.disabled = false;
    }
  });
}

// The emulated headset renders into the page's canvas at the window's size,
// in software; half the resolution (scaled up by CSS) is a quarter of the
// work, which keeps the frame loop, and so the VR message rate, up on a busy
// machine. iwer sizes the canvas whenever the session's render state changes,
// so this is checked every frame.
function halveEmulatedCanvas() {
  const c = renderer.domElement;
  if (c.width === window.innerWidth && c.height === window.innerHeight && c.width > 1) {
    c.width = Math.round(window.innerWidth / 2);
    c.height = Math.round(window.innerHeight / 2);
    c.style.width = '100%';
    c.style.height = '100%';
  }
}

function onSessionEnd() {
  session = null;
  teleop.xrActive = false;
  held.deadman = held.clutch = held.gripper = false;
  controllerMarker.visible = false;
  robotRoot.matrix.copy(DESKTOP_ROBOT_MATRIX);
  enterButton.textContent = 'Enter VR';
  send({ type: 'release' });
}

window.addEventListener('resize', () => {
  if (renderer.xr.isPresenting) return;
  camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight);
});

// Frame timing (exponential averages, ms) for diagnosing a slow frame loop:
// in VR the message rate is the frame rate.
teleop.frameStats = { frames: 0, intervalMs: 0, maxIntervalMs: 0, renderMs: 0 };
let lastFrameAt = null;
renderer.setAnimationLoop((time, frame) => {
  const t0 = performance.now();
  if (frame) {
    if (EMULATE) halveEmulatedCanvas();
    try { streamController(frame); } catch (e) { noteError(e); }
  } else {
    controls.update();
  }
  renderer.render(scene, camera);
  const fs = teleop.frameStats;
  if (lastFrameAt !== null) {
    const dt = t0 - lastFrameAt;
    fs.intervalMs += 0.1 * (dt - fs.intervalMs);
    fs.maxIntervalMs = Math.max(fs.maxIntervalMs, dt);
  }
  fs.renderMs += 0.1 * (performance.now() - t0 - fs.renderMs);
  fs.frames++;
  lastFrameAt = t0;
});

connect();
setupXR();
