// The live side of the app: the robot's event stream (read with fetch, since EventSource cannot
// send the Authorization header), the lease holder's heartbeat, and the live displays (rod-force
// chart, body-angle gauge, back-pressure heat map, position track). Every display keeps a fixed
// amount of memory (ring buffers, a fixed set of nodes) and redraws at most once per animation
// frame, so a long transfer never grows the page.

import { api, ApiError, session } from './api.js';
import { h } from './ui.js';

/** No event for this long means the connection is lost: state events come 10 times a second. */
export const STREAM_SILENCE_MS = 1000;
/** Reconnection backoff, ms: doubles from the first to the last. */
const BACKOFF_FIRST_MS = 250;
const BACKOFF_MAX_MS = 4000;
/** Heartbeat period while the page holds the lease, ms: the server's limit is 500 ms. */
export const HEARTBEAT_EVERY_MS = 150;
/** A heartbeat request that takes longer than this is abandoned, ms. */
const HEARTBEAT_TIMEOUT_MS = 1000;
/** Rod-force samples kept for the live chart: 12 s at the stream's 20 Hz. */
export const FORCE_HISTORY = 240;

const SVG_NS = 'http://www.w3.org/2000/svg';
function s(tag, attrs) {
  const el = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs || {})) el.setAttribute(k, String(v));
  return el;
}

// --- the event stream -----------------------------------------------------------------------

/**
 * Reads `/api/v1/robot/events` and calls `handlers.state/telemetry/pressure(data)` per event,
 * `handlers.connection(true|false)` when it connects or is lost. Reconnects with backoff.
 */
export class EventStream {
  constructor(handlers) {
    this.handlers = handlers;
    this.stopped = false;
    this.connected = false;
    this.lastEventAt = 0;
    this.controller = null;
    this.backoff = BACKOFF_FIRST_MS;
    this.watchdog = setInterval(() => this.checkSilence(), 200);
    this.onOffline = () => this.lost();
    window.addEventListener('offline', this.onOffline);
    this.loop();
  }

  stop() {
    this.stopped = true;
    clearInterval(this.watchdog);
    window.removeEventListener('offline', this.onOffline);
    if (this.controller) this.controller.abort();
  }

  checkSilence() {
    if (this.connected && performance.now() - this.lastEventAt > STREAM_SILENCE_MS) this.lost();
  }

  lost() {
    if (this.controller) this.controller.abort();
    if (this.connected || this.lastEventAt === 0) {
      this.connected = false;
      this.handlers.connection(false);
    }
  }

  seen() {
    this.lastEventAt = performance.now();
    if (!this.connected) {
      this.connected = true;
      this.backoff = BACKOFF_FIRST_MS;
      this.handlers.connection(true);
    }
  }

  dispatch(event, data) {
    this.seen();
    const f = this.handlers[event];
    if (!f) return;
    let value;
    try { value = JSON.parse(data); } catch { return; }
    f(value);
  }

  async loop() {
    while (!this.stopped) {
      const controller = new AbortController();
      this.controller = controller;
      try {
        const res = await fetch('/api/v1/robot/events', {
          headers: { Authorization: 'Bearer ' + session.token, Accept: 'text/event-stream' },
          cache: 'no-store',
          signal: controller.signal,
        });
        if (res.status === 401 || res.status === 403) {
          this.handlers.refused && this.handlers.refused(res.status);
          return;
        }
        if (!res.ok || !res.body) throw new Error('HTTP ' + res.status);
        await this.read(res.body.getReader());
      } catch {
        // Lost or aborted: reconnect below.
      }
      if (this.stopped) return;
      this.lost();
      await new Promise((r) => setTimeout(r, this.backoff));
      this.backoff = Math.min(this.backoff * 2, BACKOFF_MAX_MS);
    }
  }

  /** Parses `event:`/`data:` lines; a blank line ends an event; `:` lines are keep-alives. */
  async read(reader) {
    const decoder = new TextDecoder();
    let buffer = '';
    let event = 'message';
    let data = [];
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      buffer += decoder.decode(value, { stream: true });
      let nl;
      while ((nl = buffer.indexOf('\n')) >= 0) {
        let line = buffer.slice(0, nl);
        buffer = buffer.slice(nl + 1);
        if (line.endsWith('\r')) line = line.slice(0, -1);
        if (line === '') {
          if (data.length) this.dispatch(event, data.join('\n'));
          event = 'message';
          data = [];
        } else if (line.startsWith(':')) {
          this.seen();
        } else {
          const colon = line.indexOf(':');
          const name = colon < 0 ? line : line.slice(0, colon);
          let v = colon < 0 ? '' : line.slice(colon + 1);
          if (v.startsWith(' ')) v = v.slice(1);
          if (name === 'event') event = v;
          else if (name === 'data') data.push(v);
        }
      }
    }
  }
}

// --- the heartbeat --------------------------------------------------------------------------

/**
 * Sends the lease holder's heartbeat every HEARTBEAT_EVERY_MS while started. Calls
 * `onLeaseLost(error)` when the server says the lease is no longer this page's, and
 * `onHealth(msSinceLastAnswer)` on every tick so the app can show a lapse at once.
 */
export class Heartbeat {
  constructor({ onLeaseLost, onHealth }) {
    this.onLeaseLost = onLeaseLost;
    this.onHealth = onHealth;
    this.timer = null;
    this.inFlight = false;
    this.lastOkAt = performance.now();
    this.leaseId = null;
  }

  start(leaseId) {
    this.leaseId = leaseId;
    this.lastOkAt = performance.now();
    if (!this.timer) this.timer = setInterval(() => this.tick(), HEARTBEAT_EVERY_MS);
    this.tick();
  }

  stop() {
    clearInterval(this.timer);
    this.timer = null;
    this.leaseId = null;
  }

  get running() { return this.timer !== null; }

  async tick() {
    this.onHealth(performance.now() - this.lastOkAt);
    if (this.inFlight || !this.leaseId) return;
    this.inFlight = true;
    const leaseId = this.leaseId;
    try {
      await api('POST', '/api/v1/robot/heartbeat', { lease_id: leaseId }, { timeoutMs: HEARTBEAT_TIMEOUT_MS });
      this.lastOkAt = performance.now();
    } catch (err) {
      if (err instanceof ApiError && err.code === 'no_lease' && this.leaseId === leaseId) {
        this.stop();
        this.onLeaseLost(err);
      }
      // Anything else (busy, network): the next tick tries again; the lapse shows meanwhile.
    } finally {
      this.inFlight = false;
    }
  }
}

// --- ring buffer ----------------------------------------------------------------------------

/** A fixed number of samples of `width` values each; the oldest is overwritten. */
export class Ring {
  constructor(capacity, width) {
    this.capacity = capacity;
    this.width = width;
    this.values = new Float32Array(capacity * width);
    this.times = new Float64Array(capacity);
    this.start = 0;
    this.length = 0;
  }

  push(t, values) {
    const i = (this.start + this.length) % this.capacity;
    this.times[i] = t;
    for (let k = 0; k < this.width; k++) {
      const v = values[k];
      this.values[i * this.width + k] = typeof v === 'number' ? v : NaN;
    }
    if (this.length < this.capacity) this.length++;
    else this.start = (this.start + 1) % this.capacity;
  }

  clear() { this.start = 0; this.length = 0; }

  /** The n-th oldest sample's index into the arrays. */
  at(n) { return (this.start + n) % this.capacity; }
}

// --- displays -------------------------------------------------------------------------------

/** Rod colours on white and their dash patterns (the same as the server's plots). */
export const ROD_COLOURS = ['#0060a0', '#b34700', '#00704f', '#8b2f74'];
const ROD_DASHES = [[], [9, 4], [2, 3], [12, 4, 2, 4]];
const LIMIT_COLOUR = '#b00020';

/** Calls `draw` at most once per animation frame after `mark()`. */
class Painter {
  constructor(draw) { this.draw = draw; this.pending = false; }
  mark() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => { this.pending = false; this.draw(); });
  }
}

/** Sizes a canvas to its box at the device's pixel ratio; returns the 2D context. */
function fit(canvas) {
  const ratio = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth * ratio));
  const hgt = Math.max(1, Math.round(canvas.clientHeight * ratio));
  if (canvas.width !== w || canvas.height !== hgt) { canvas.width = w; canvas.height = hgt; }
  const ctx = canvas.getContext('2d');
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  return ctx;
}

/** The four rod forces over the last seconds, against the rod rating. */
export class ForceChart {
  constructor(limitN) {
    this.limitN = limitN;
    this.ring = new Ring(FORCE_HISTORY, 4);
    this.canvas = h('canvas', { class: 'chart', role: 'img', 'aria-label': 'Rod forces over the last 12 seconds' });
    this.readout = h('p', { class: 'readout', 'aria-live': 'off' });
    this.legend = h('ul', { class: 'legend' },
      ROD_COLOURS.map((c, i) => h('li', {}, h('span', { class: `swatch rod${i + 1}` }), `Rod ${i + 1}`)),
      h('li', {}, h('span', { class: 'swatch limit' }), `Rating ${Math.round(limitN)} N`));
    this.el = h('div', { class: 'force-chart' }, this.canvas, this.legend, this.readout);
    this.painter = new Painter(() => this.draw());
  }

  push(t, forces) {
    this.ring.push(t, forces);
    this.readout.textContent = forces.map((f, i) => `Rod ${i + 1}: ${typeof f === 'number' ? Math.round(f) : '–'} N`).join(' · ');
    this.painter.mark();
  }

  clear() { this.ring.clear(); this.painter.mark(); }

  draw() {
    const ctx = fit(this.canvas);
    const W = this.canvas.clientWidth, H = this.canvas.clientHeight;
    const L = 52, R = 8, T = 8, B = 22;
    ctx.clearRect(0, 0, W, H);
    const r = this.ring;
    let lo = 0, hi = this.limitN * 1.1;
    for (let n = 0; n < r.length; n++) {
      const i = r.at(n);
      for (let k = 0; k < 4; k++) {
        const v = r.values[i * 4 + k];
        if (v < lo) lo = v;
        if (v > hi) hi = v;
      }
    }
    const y = (v) => T + (hi - v) / (hi - lo) * (H - T - B);
    ctx.font = '12px system-ui, sans-serif';
    ctx.fillStyle = '#1a1a1a';
    ctx.strokeStyle = '#d9d9d9';
    ctx.lineWidth = 1;
    ctx.textAlign = 'right';
    ctx.textBaseline = 'middle';
    const step = hi - lo > 2000 ? 500 : 250;
    for (let v = Math.ceil(lo / step) * step; v <= hi; v += step) {
      ctx.beginPath(); ctx.moveTo(L, y(v)); ctx.lineTo(W - R, y(v)); ctx.stroke();
      ctx.fillText(String(v), L - 6, y(v));
    }
    ctx.textAlign = 'center';
    ctx.textBaseline = 'alphabetic';
    ctx.fillText('N, last 12 s', L + 40, H - 6);
    ctx.strokeStyle = LIMIT_COLOUR;
    ctx.lineWidth = 2;
    ctx.setLineDash([8, 5]);
    ctx.beginPath(); ctx.moveTo(L, y(this.limitN)); ctx.lineTo(W - R, y(this.limitN)); ctx.stroke();
    if (r.length < 2) { ctx.setLineDash([]); return; }
    const t0 = r.times[r.at(0)], t1 = r.times[r.at(r.length - 1)];
    const span = Math.max(t1 - t0, 1e-3);
    const x = (t) => L + (t - t0) / span * (W - L - R);
    ctx.lineWidth = 2.5;
    for (let k = 0; k < 4; k++) {
      ctx.strokeStyle = ROD_COLOURS[k];
      ctx.setLineDash(ROD_DASHES[k]);
      ctx.beginPath();
      let pen = false;
      for (let n = 0; n < r.length; n++) {
        const i = r.at(n);
        const v = r.values[i * 4 + k];
        if (Number.isNaN(v)) { pen = false; continue; }
        if (pen) ctx.lineTo(x(r.times[i]), y(v)); else ctx.moveTo(x(r.times[i]), y(v));
        pen = true;
      }
      ctx.stroke();
    }
    ctx.setLineDash([]);
  }
}

/**
 * What the body angle means in each phase, in a nurse's words: the comfortable band is where the
 * carry holds the patient; lifting and lowering pass through lower angles on purpose (the patient
 * leans back into the band after leaving the seat, and forward again to sit down), so an angle
 * below the band is normal there and only worth a word in the carry.
 */
export function bodyAngleWords(deg, phase, lo, hi) {
  const band = `${lo}°–${hi}°`;
  if (typeof deg !== 'number' || !Number.isFinite(deg)) return 'No reading';
  const where = deg < lo ? 'below' : deg > hi ? 'above' : 'in';
  switch (phase) {
    case 'lift':
      return where === 'in' ? `In the comfortable band (${band}): the carry can begin`
        : `Normal while lifting: the patient leans back into the comfortable band (${band}) before the carry`;
    case 'steady_transport':
      return where === 'in' ? `In the comfortable band (${band}), as it should be while carrying`
        : `Outside the comfortable band (${band}) while carrying: pause and check the patient`;
    case 'lower':
      return `Normal while lowering: the patient leans forward to sit down (the carry's band is ${band})`;
    case 'approach': case 'awaiting_sling': case 'idle': case 'completed': case 'aborted': case 'recovered':
      return `No one is carried now: the comfortable band (${band}) applies to the carry`;
    default:
      return where === 'in' ? `In the comfortable band (${band})`
        : `${where === 'below' ? 'Below' : 'Above'} the carry's comfortable band (${band})`;
  }
}

/** Smallest label on the live screen, CSS px: readable at arm's length on a tablet (ours). */
export const LABEL_MIN_PX = 15;

/**
 * The body angle on a dial, the comfortable band marked. A fixed set of SVG nodes; the tick
 * labels are HTML over the dial so they keep their size in CSS pixels however small the dial is.
 */
export class Gauge {
  constructor(bandMinDeg, bandMaxDeg) {
    // The dial's range, degrees (ours: the band with room on both sides).
    this.min = 0;
    this.max = 40;
    this.band = [bandMinDeg, bandMaxDeg];
    const cx = 110, cy = 110, r = 90;
    this.geom = { cx, cy, r };
    // The view box, as numbers, to place the HTML labels in percent of the dial.
    const vb = [-30, -14, 280, 158];
    const svg = s('svg', { viewBox: vb.join(' '), class: 'gauge', role: 'img', 'aria-label': 'Body angle' });
    svg.append(s('path', { d: this.arc(this.min, this.max, r), fill: 'none', stroke: '#c8ccd2', 'stroke-width': 18 }));
    svg.append(s('path', { d: this.arc(bandMinDeg, bandMaxDeg, r), fill: 'none', stroke: '#1b7837', 'stroke-width': 18 }));
    const dial = h('div', { class: 'gauge-dial' }, svg);
    for (const v of [this.min, bandMinDeg, bandMaxDeg, this.max]) {
      const [x, y] = this.point(v, r + 22);
      const tick = h('span', { class: 'gauge-tick', 'aria-hidden': 'true' }, `${v}°`);
      // Through the CSSOM: the page's Content-Security-Policy refuses style attributes.
      tick.style.left = `${((x - vb[0]) / vb[2] * 100).toFixed(2)}%`;
      tick.style.top = `${((y - vb[1]) / vb[3] * 100).toFixed(2)}%`;
      dial.append(tick);
    }
    this.needle = s('line', { x1: cx, y1: cy, x2: cx, y2: cy - r + 4, stroke: '#1a1a1a', 'stroke-width': 4, 'stroke-linecap': 'round' });
    svg.append(this.needle, s('circle', { cx, cy, r: 7, fill: '#1a1a1a' }));
    this.value = s('text', { x: cx, y: cy + 28, 'text-anchor': 'middle', 'font-size': 26, 'font-weight': 'bold', fill: '#1a1a1a' });
    svg.append(this.value);
    this.words = h('p', { class: 'gauge-words', 'data-testid': 'gauge-words' });
    this.el = h('div', { class: 'gauge-box' }, dial, this.words);
    this.latest = null;
    this.phase = null;
    this.painter = new Painter(() => this.draw());
    this.set(null);
  }

  angle(v) {
    const f = (Math.min(Math.max(v, this.min), this.max) - this.min) / (this.max - this.min);
    return Math.PI * (1 - f);
  }

  point(v, r) {
    const a = this.angle(v);
    return [this.geom.cx + r * Math.cos(a), this.geom.cy - r * Math.sin(a)];
  }

  arc(a, b, r) {
    const [x0, y0] = this.point(a, r), [x1, y1] = this.point(b, r);
    return `M${x0.toFixed(1)},${y0.toFixed(1)} A${r},${r} 0 0 1 ${x1.toFixed(1)},${y1.toFixed(1)}`;
  }

  /** The angle, degrees, and the phase it was read in (what is normal depends on it). */
  set(deg, phase) { this.latest = deg; this.phase = phase ?? null; this.painter.mark(); }

  draw() {
    const deg = this.latest;
    const ok = typeof deg === 'number' && Number.isFinite(deg);
    const rot = ok ? 90 - this.angle(deg) * 180 / Math.PI : -90;
    this.needle.setAttribute('transform', `rotate(${rot.toFixed(1)} ${this.geom.cx} ${this.geom.cy})`);
    this.value.textContent = ok ? `${deg.toFixed(1)}°` : '–';
    const [lo, hi] = this.band;
    const text = bodyAngleWords(deg, this.phase, lo, hi);
    if (this.words.textContent !== text) this.words.textContent = text;
  }
}

/** Pressure colour ramp, low to high (dark blue → teal → yellow → red), as RGB. */
const RAMP = [[33, 50, 120], [30, 120, 160], [60, 170, 110], [240, 200, 40], [220, 90, 30], [170, 0, 30]];
/** The heat map's top of scale, kPa (the paper's measured peak was 26.6 kPa, section 6.2). */
export const HEAT_MAX_KPA = 30;

function rampColour(f) {
  const x = Math.min(Math.max(f, 0), 1) * (RAMP.length - 1);
  const i = Math.min(Math.floor(x), RAMP.length - 2);
  const t = x - i;
  return RAMP[i].map((v, k) => Math.round(v + (RAMP[i + 1][k] - v) * t));
}

/** The back-pressure map as a heat map (rows along the spine, shoulders at the top). */
export class HeatMap {
  constructor(rows, cols) {
    this.rows = rows;
    this.cols = cols;
    this.kpa = new Float32Array(rows * cols);
    this.have = false;
    this.image = null;
    this.canvas = h('canvas', { class: 'heat', role: 'img', 'aria-label': 'Back pressure map, shoulders at the top' });
    this.readout = h('p', { class: 'readout' }, 'No pressure map yet');
    const scale = h('div', { class: 'heat-scale', 'aria-hidden': 'true' },
      h('span', {}, '0'), h('span', { class: 'heat-bar' }), h('span', {}, `${HEAT_MAX_KPA} kPa`));
    this.el = h('div', { class: 'heat-box' },
      h('p', { class: 'heat-label' }, 'Shoulders'), this.canvas, h('p', { class: 'heat-label' }, 'Lower back'), scale, this.readout);
    this.painter = new Painter(() => this.draw());
  }

  set(map) {
    if (!map || map.rows !== this.rows || map.cols !== this.cols || !Array.isArray(map.kpa)) return;
    let peak = 0, sum = 0;
    for (let i = 0; i < this.kpa.length; i++) {
      const v = Number(map.kpa[i]) || 0;
      this.kpa[i] = v;
      sum += v;
      if (v > peak) peak = v;
    }
    this.have = true;
    this.readout.textContent = `Peak ${peak.toFixed(1)} kPa · mean ${(sum / this.kpa.length).toFixed(1)} kPa`;
    this.painter.mark();
  }

  draw() {
    // One canvas pixel per taxel; CSS scales it up without smoothing.
    if (this.canvas.width !== this.cols || this.canvas.height !== this.rows) {
      this.canvas.width = this.cols;
      this.canvas.height = this.rows;
      this.image = null;
    }
    const ctx = this.canvas.getContext('2d');
    if (!this.image) this.image = ctx.createImageData(this.cols, this.rows);
    if (!this.have) { ctx.clearRect(0, 0, this.cols, this.rows); return; }
    const px = this.image.data;
    for (let i = 0; i < this.kpa.length; i++) {
      const c = rampColour(this.kpa[i] / HEAT_MAX_KPA);
      px[i * 4] = c[0]; px[i * 4 + 1] = c[1]; px[i * 4 + 2] = c[2]; px[i * 4 + 3] = 255;
    }
    ctx.putImageData(this.image, 0, 0);
  }
}

/**
 * Where the robot is along the transfer: start, the patient's seat, the destination. The marks'
 * labels are HTML under the track, in CSS pixels, pushed apart when the marks are close.
 */
export class PositionTrack {
  constructor(approachM) {
    this.approachM = approachM;
    this.vb = [-20, 0, 340, 52];
    const svg = s('svg', { viewBox: this.vb.join(' '), class: 'track', role: 'img', 'aria-label': 'The robot\'s position along the transfer' });
    svg.append(s('line', { x1: 15, y1: 40, x2: 285, y2: 40, stroke: '#5f6368', 'stroke-width': 4, 'stroke-linecap': 'round' }));
    this.marks = [0, 1, 2].map(() => {
      const g = s('g', {});
      g.append(s('line', { x1: 0, y1: 30, x2: 0, y2: 50, stroke: '#1a1a1a', 'stroke-width': 2 }));
      svg.append(g);
      return g;
    });
    this.labels = ['Start', 'Seat', 'Destination'].map((t) => h('span', { class: 'track-label' }, t));
    this.robot = s('rect', { x: -10, y: 22, width: 20, height: 14, rx: 3, fill: '#0b5cad' });
    svg.append(this.robot);
    this.numbers = h('p', { class: 'readout' });
    this.labelRow = h('div', { class: 'track-labels', 'aria-hidden': 'true' }, this.labels);
    this.el = h('div', { class: 'track-box' }, svg, this.labelRow, this.numbers);
    this.plan = null;
    this.latest = null;
    this.painter = new Painter(() => this.draw());
  }

  /** The transfer's path: chassis position at its start, m, and the distance between seats, m. */
  setPlan(startM, distanceM) { this.plan = { startM, distanceM }; this.painter.mark(); }

  set(state) { this.latest = state; this.painter.mark(); }

  /** Places the labels under their marks (fractions of the width), inside the row, apart. */
  placeLabels(fractions) {
    const width = this.labelRow.clientWidth;
    if (!width) return;
    const gap = 6;
    const w = this.labels.map((l) => l.offsetWidth);
    const left = fractions.map((f, i) => Math.min(Math.max(f * width - w[i] / 2, 0), width - w[i]));
    for (let i = 1; i < left.length; i++) left[i] = Math.max(left[i], left[i - 1] + w[i - 1] + gap);
    for (let i = left.length - 1; i >= 0; i--) {
      const limit = i === left.length - 1 ? width - w[i] : left[i + 1] - gap - w[i];
      left[i] = Math.max(Math.min(left[i], limit), 0);
    }
    this.labels.forEach((l, i) => { l.style.left = `${left[i].toFixed(1)}px`; });
  }

  draw() {
    const st = this.latest;
    const plan = this.plan || { startM: 0, distanceM: 0 };
    const total = Math.max(this.approachM + plan.distanceM, 0.5);
    const x = (m) => 15 + Math.min(Math.max(m / total, 0), 1) * 270;
    const at = [0, this.approachM, this.approachM + plan.distanceM].map(x);
    at.forEach((v, i) => this.marks[i].setAttribute('transform', `translate(${v.toFixed(1)} 0)`));
    this.placeLabels(at.map((v) => (v - this.vb[0]) / this.vb[2]));
    if (!st) return;
    const along = typeof st.chassis_m === 'number' ? st.chassis_m - plan.startM : 0;
    this.robot.setAttribute('transform', `translate(${x(along).toFixed(1)} 0)`);
    const mm = (v) => (typeof v === 'number' ? `${Math.round(v * 1000)} mm` : '–');
    const m = (v) => (typeof v === 'number' ? `${v.toFixed(2)} m` : '–');
    const deg = (v) => (typeof v === 'number' ? `${v.toFixed(1)}°` : '–');
    this.numbers.textContent = `Chassis ${m(st.chassis_m)} · lift ${mm(st.lift_m)} · slide ${mm(st.slide_m)} · turn ${deg(st.slewing_deg)}`;
  }
}
