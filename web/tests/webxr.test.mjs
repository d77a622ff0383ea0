// End-to-end test of the WebXR operator page against a running `teleop serve`
// (scripts/webxr-test.sh starts one with web/tests/serve-webxr.toml).
//
// Headless Debian Chromium, driven by playwright-core, opens the page with
// `?emulate=1` (the iwer emulated Meta Quest 3), enters VR, holds the
// deadman and raises the emulated right controller by 0.15 m over 2 s. It
// asserts that the supervisor reached "tracking" and that the robot's tip
// moved at least 5 cm in the direction R(robot_T_vr) * delta, then takes a
// screenshot (out/webxr.png) and counts the robot-coloured pixels in it.
//
// Environment: TELEOP_URL (default http://127.0.0.1:18787/), CHROMIUM
// (default /usr/bin/chromium), WEBXR_SCREENSHOT (default <repo>/out/webxr.png),
// WEBXR_TIMEOUT_S (default 90).
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';
import { PNG } from 'pngjs';

const HERE = path.dirname(fileURLToPath(import.meta.url));
const REPO = path.resolve(HERE, '..', '..');
const BASE_URL = process.env.TELEOP_URL || 'http://127.0.0.1:18787/';
const CHROMIUM = process.env.CHROMIUM || '/usr/bin/chromium';
const SHOT = process.env.WEBXR_SCREENSHOT || path.join(REPO, 'out', 'webxr.png');
const TIMEOUT_S = Number(process.env.WEBXR_TIMEOUT_S || 90);

const MOVE_M = 0.15; // controller displacement
// +y in the XR frame (up); down instead when the tip is already high (a
// service reused by an earlier run, WEBXR_EXTERNAL_SERVER=1).
const MOVE_AXIS_UP = [0, 1, 0];
const HIGH_TIP_Z_M = 0.65;
const MOVE_S = 2.0;
const MIN_TIP_MOVE_M = 0.05;
const MIN_COSINE = 0.8;
const MIN_ROBOT_PIXELS = 500;

// The flags Chromium needs on this kind of machine (docs/webxr.md): no
// sandbox as root, no GPU (WebGL2 runs on SwiftShader through ANGLE), and no
// background connections (the network is closed).
export const CHROMIUM_ARGS = [
  '--headless',
  '--no-sandbox',
  '--disable-gpu',
  '--disable-quic',
  '--no-first-run',
  '--disable-background-networking',
  '--disable-component-update',
  '--disable-sync',
  '--use-angle=swiftshader',
  '--enable-unsafe-swiftshader',
  '--window-size=960,600',
];

const t0 = Date.now();
const log = (...a) => console.log(`[webxr ${((Date.now() - t0) / 1000).toFixed(1)}s]`, ...a);

class TestFailure extends Error {}
function check(cond, msg) { if (!cond) throw new TestFailure(msg); }

// --- small vector helpers -----------------------------------------------------
const sub = (a, b) => a.map((v, i) => v - b[i]);
const dot = (a, b) => a.reduce((s, v, i) => s + v * b[i], 0);
const norm = (a) => Math.sqrt(dot(a, a));
function qrot(q, v) {
  const [x, y, z, w] = q;
  const [vx, vy, vz] = v;
  const tx = 2 * (y * vz - z * vy); const ty = 2 * (z * vx - x * vz); const tz = 2 * (x * vy - y * vx);
  return [vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx)];
}

// Orange like the page's ROBOT_COLOR (#ff7f2a) under its lighting: red
// dominant, green clearly above blue. Red axis lines, blue obstacles and the
// grey grid do not qualify.
export function isRobotPixel(r, g, b) {
  return r >= 140 && r - g >= 50 && g - b >= 35 && g >= 45 && b <= 110;
}

export function countRobotPixels(pngBuffer) {
  const png = PNG.sync.read(pngBuffer);
  let n = 0;
  for (let i = 0; i < png.data.length; i += 4) {
    if (isRobotPixel(png.data[i], png.data[i + 1], png.data[i + 2])) n++;
  }
  return { count: n, width: png.width, height: png.height };
}

async function waitFor(page, what, fn, arg, timeoutMs) {
  try {
    await page.waitForFunction(fn, arg, { timeout: timeoutMs, polling: 50 });
  } catch (e) {
    const t = await page.evaluate(() => {
      const x = window.__teleop;
      if (!x) return null;
      return { connected: x.connected, xrActive: x.xrActive, sent: x.sent, statesReceived: x.statesReceived,
        supervisorSeen: x.supervisorSeen, control: x.lastState?.control, rejected: x.rejected, refused: x.refused, errors: x.errors,
        frameStats: x.frameStats, maxSendGapMs: x.maxSendGapMs, counters: x.lastState?.counters };
    }).catch(() => null);
    throw new TestFailure(`timed out waiting for ${what}; page state: ${JSON.stringify(t)}`);
  }
}

async function run() {
  check(fs.existsSync(CHROMIUM), `no Chromium at ${CHROMIUM} (apt-get install -y chromium)`);
  const userDataDir = fs.mkdtempSync(path.join(os.tmpdir(), 'webxr-chromium-'));
  let context = null;
  try {
    context = await chromium.launchPersistentContext(userDataDir, {
      executablePath: CHROMIUM,
      headless: true,
      args: CHROMIUM_ARGS,
      viewport: { width: 960, height: 600 },
    });
    const page = context.pages()[0] || (await context.newPage());
    const consoleLines = [];
    page.on('console', (m) => { if (m.type() === 'error' || m.type() === 'warning') consoleLines.push(`${m.type()}: ${m.text()}`); });
    page.on('pageerror', (e) => consoleLines.push(`pageerror: ${e.message}`));
    process.on('exit', () => { if (process.exitCode && consoleLines.length) console.error('page console:\n  ' + consoleLines.slice(-30).join('\n  ')); });

    const url = new URL(BASE_URL);
    url.searchParams.set('emulate', '1');
    log('open', url.href);
    await page.goto(url.href, { waitUntil: 'load', timeout: 20000 });

    await waitFor(page, 'the page to start (window.__teleop.renderer)', () => !!window.__teleop?.renderer, null, 20000);
    const gl = await page.evaluate(() => {
      const r = window.__teleop?.renderer;
      if (!r) return null;
      const ctx = r.getContext();
      const d = ctx.getExtension('WEBGL_debug_renderer_info');
      return d ? ctx.getParameter(d.UNMASKED_RENDERER_WEBGL) : ctx.getParameter(ctx.RENDERER);
    });
    check(gl, 'the page did not create its WebGL renderer');
    log('WebGL:', gl);

    await waitFor(page, 'the hello and a state message', () => window.__teleop?.lastHello && window.__teleop?.lastState, null, 20000);
    const hello = await page.evaluate(() => window.__teleop.lastHello);
    log('hello:', JSON.stringify(hello));
    check(hello.control === 'yours', `control is "${hello.control}", not "yours" (is another operator connected?)`);
    const rTvr = hello.robot_T_vr?.quaternion_xyzw;
    check(Array.isArray(rTvr) && rTvr.length === 4, 'hello has no robot_T_vr.quaternion_xyzw');
    check(await page.evaluate(() => !!window.__xrDevice), 'the iwer emulated device was not installed (window.__xrDevice)');

    await waitFor(page, 'the Enter VR button', () => !document.getElementById('enter-vr')?.disabled, null, 10000);
    await page.click('#enter-vr');
    await waitFor(page, 'the XR session and streaming', () => window.__teleop.xrActive && window.__teleop.sent > 20, null, 15000);
    log('in VR, streaming');

    // Hold the deadman (squeeze), clutch (A) released, trigger released.
    await page.evaluate(() => {
      const c = window.__xrDevice.controllers.right;
      c.updateButtonValue('squeeze', 1);
      c.updateButtonValue('a-button', 0);
      c.updateButtonValue('trigger', 0);
    });
    await waitFor(page, 'supervisor "tracking" with the deadman held',
      () => window.__teleop.lastState?.supervisor === 'tracking' && window.__teleop.lastSent?.buttons.deadman, null, 15000);
    log('tracking');
    // let the arm settle on the engagement pose
    await page.waitForTimeout(500);
    const before = await page.evaluate(() => ({
      tip: window.__teleop.lastState.tip.position.slice(),
      grip: window.__teleop.lastSent.pose.position.slice(),
      seq: window.__teleop.lastSent.seq,
      stamp_ns: window.__teleop.lastSent.stamp_ns,
    }));

    const MOVE_AXIS = before.tip[2] > HIGH_TIP_Z_M ? MOVE_AXIS_UP.map((v) => -v) : MOVE_AXIS_UP;
    log(`tip at ${JSON.stringify(before.tip.map((v) => +v.toFixed(4)))}; moving the controller ${MOVE_M} m along ${JSON.stringify(MOVE_AXIS)} (XR frame) over ${MOVE_S} s`);
    // Move the controller smoothly (minimum-jerk profile) over MOVE_S seconds.
    await page.evaluate(async ({ axis, dist, secs }) => {
      window.__teleop.maxSendGapMs = 0;
      const c = window.__xrDevice.controllers.right;
      const p0 = [c.position.x, c.position.y, c.position.z];
      const t0 = performance.now();
      await new Promise((resolve) => {
        const step = () => {
          const s = Math.min((performance.now() - t0) / (secs * 1000), 1);
          const a = s * s * s * (10 - 15 * s + 6 * s * s);
          c.position.set(p0[0] + axis[0] * dist * a, p0[1] + axis[1] * dist * a, p0[2] + axis[2] * dist * a);
          if (s < 1) requestAnimationFrame(step); else resolve();
        };
        requestAnimationFrame(step);
      });
    }, { axis: MOVE_AXIS, dist: MOVE_M, secs: MOVE_S });
    log('controller moved');

    // Wait for the tip to settle (it lags the target), at most 5 s.
    let last = null;
    for (let i = 0; i < 25; i++) {
      await page.waitForTimeout(200);
      const tip = await page.evaluate(() => window.__teleop.lastState.tip.position.slice());
      if (last && norm(sub(tip, last)) < 0.0005) break;
      last = tip;
    }
    const after = await page.evaluate(() => ({
      tip: window.__teleop.lastState.tip.position.slice(),
      grip: window.__teleop.lastSent.pose.position.slice(),
      seq: window.__teleop.lastSent.seq,
      stamp_ns: window.__teleop.lastSent.stamp_ns,
      supervisor: window.__teleop.lastState.supervisor,
      seen: window.__teleop.supervisorSeen.slice(),
      sent: window.__teleop.sent,
      maxGapMs: window.__teleop.maxSendGapMs,
      rejected: window.__teleop.rejected.slice(),
      counters: window.__teleop.lastState.counters,
    }));

    const gripDelta = sub(after.grip, before.grip);
    const tipDelta = sub(after.tip, before.tip);
    const expected = qrot(rTvr, gripDelta);
    const moved = norm(tipDelta);
    const cosine = moved > 0 && norm(expected) > 0 ? dot(tipDelta, expected) / (moved * norm(expected)) : 0;
    log(`grip moved ${norm(gripDelta).toFixed(4)} m (XR frame ${JSON.stringify(gripDelta.map((v) => +v.toFixed(4)))})`);
    log(`tip moved ${moved.toFixed(4)} m (robot frame ${JSON.stringify(tipDelta.map((v) => +v.toFixed(4)))}), expected direction ${JSON.stringify(expected.map((v) => +v.toFixed(4)))}, cosine ${cosine.toFixed(4)}`);
    const rateHz = (after.seq - before.seq) / ((after.stamp_ns - before.stamp_ns) * 1e-9);
    const fstats = await page.evaluate(() => window.__teleop.frameStats);
    log(`VR messages at ${rateHz.toFixed(1)} Hz during the motion (longest gap ${after.maxGapMs.toFixed(0)} ms; XR frame interval ${fstats.intervalMs.toFixed(1)} ms)`);
    log(`supervisor now "${after.supervisor}", seen ${JSON.stringify(after.seen)}; messages sent ${after.sent}; counters ${JSON.stringify(after.counters)}`);
    check(after.rejected.length === 0, `the server rejected messages: ${JSON.stringify(after.rejected)}`);
    // The server's rejection counters for what the page must never send.
    for (const k of ['malformed', 'non_finite', 'non_unit_quaternion', 'wrong_controller', 'out_of_order', 'jump', 'oversized']) {
      const v = after.counters?.[k];
      check(v === undefined || v === 0, `the server counted ${v} "${k}" message(s) from the page`);
    }
    check(norm(gripDelta) > MOVE_M * 0.9, `the emulated controller moved only ${norm(gripDelta).toFixed(4)} m`);
    check(after.seen.includes('tracking'), 'the supervisor never reached "tracking"');
    check(moved >= MIN_TIP_MOVE_M, `the tip moved ${moved.toFixed(4)} m, less than ${MIN_TIP_MOVE_M} m`);
    check(cosine > MIN_COSINE, `the tip moved in the wrong direction: cosine ${cosine.toFixed(4)} <= ${MIN_COSINE}`);

    // Screenshot (the emulated headset's view, both eyes) and the robot's pixels.
    fs.mkdirSync(path.dirname(SHOT), { recursive: true });
    const png = await page.screenshot({ path: SHOT });
    const px = countRobotPixels(png);
    log(`screenshot ${SHOT} (${px.width}x${px.height}): ${px.count} robot-coloured pixels`);
    check(px.count > MIN_ROBOT_PIXELS, `the screenshot shows ${px.count} robot-coloured pixels, not more than ${MIN_ROBOT_PIXELS}`);

    // Leave: release the deadman, end the session (the page sends "release").
    await page.evaluate(() => window.__xrDevice.controllers.right.updateButtonValue('squeeze', 0));
    await page.waitForTimeout(100);
    await page.evaluate(() => window.__xrDevice.activeSession?.end());
    log(`PASS: tip ${moved.toFixed(4)} m, cosine ${cosine.toFixed(4)}, ${px.count} robot pixels, ${((Date.now() - t0) / 1000).toFixed(1)} s`);
  } finally {
    if (context) await context.close().catch(() => {});
    fs.rmSync(userDataDir, { recursive: true, force: true });
  }
}

const timer = setTimeout(() => {
  console.error(`FAIL: the WebXR test did not finish within ${TIMEOUT_S} s`);
  process.exit(1);
}, TIMEOUT_S * 1000);

run().then(() => {
  clearTimeout(timer);
  process.exit(0);
}, (e) => {
  clearTimeout(timer);
  console.error(`FAIL: ${e instanceof TestFailure ? e.message : (e?.stack || e)}`);
  process.exitCode = 1;
  setTimeout(() => process.exit(1), 50);
});
