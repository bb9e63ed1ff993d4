// The app's shell: sign-in, the caller's role and what it may call (from /api/v1/me), the
// navigation and the hash router, the event stream and the heartbeat shared by every screen, the
// alerts that tell a nurse at once when something is wrong, and the emergency-stop button. On the
// fleet (`nursebot fleet serve`, its page marked <html data-site="fleet">) the same shell shows the
// staff's screens across robots and the fleet page; the fleet's /api/v1/me lists only those routes.

import { api, ApiError, session, setUnauthorizedHandler } from './api.js';
import {
  h, field, showError, clearErrors, showAlert, clearAlert, clearAllAlerts, words, capital,
  FAULT_WORDS,
} from './ui.js';
import { EventStream, Heartbeat } from './live.js';
import { setupScreen, liveScreen, surveyScreen } from './nurse.js';
import { historyScreen, transferScreen, reportScreen } from './staff.js';
import { fleetScreen } from './fleet.js';

/** Whether this page is the fleet's: staff screens across robots, no robot to command. */
const FLEET = document.documentElement.dataset.site === 'fleet';

/** Phases in which a fault is still holding the robot. */
const FAULT_HOLDS = ['held', 'emergency_stopped', 'recovery_required', 'abort_hold'];
/** What the robot does after a fault, by the phase it left the robot in. */
const HOLD_WORDS = {
  emergency_stopped: 'The robot is stopped and braked.',
  held: 'The robot is holding the patient still.',
  recovery_required: 'The robot needs a recovery.',
  abort_hold: 'The robot is holding the patient.',
};
/** What to do after a fault, by the phase it left the robot in. */
const FAULT_NEXT = {
  emergency_stopped: 'Stay with the patient. When it is safe, take control and press “Release emergency stop”; then Resume or Abort.',
  held: 'Stay with the patient. If the robot is still on its path, Resume; otherwise recover: the robot lowers the patient slowly onto a surface within reach.',
  recovery_required: 'Stay with the patient. Take control and recover onto a surface within reach.',
  abort_hold: 'Bring a surface within reach and lower the patient onto it.',
};

const main = document.getElementById('main');
const nav = document.getElementById('nav');
const who = document.getElementById('who');
const signOutBtn = document.getElementById('signout');
const estopSlot = document.getElementById('estop-slot');

const listeners = { state: new Set(), telemetry: new Set(), pressure: new Set(), lease: new Set() };
function emit(kind, value) { for (const f of listeners[kind]) f(value); }

const app = {
  fleet: FLEET,
  me: null,
  limits: null,
  state: null,
  allowed: new Set(),
  /** Whether the role may call `METHOD /route/template`. */
  can(method, route) { return this.allowed.has(`${method} ${route}`); },
  /** Subscribes to state, telemetry, pressure or lease changes; returns the unsubscribe. */
  on(kind, f) { listeners[kind].add(f); return () => listeners[kind].delete(f); },
  go(hash) { if (location.hash === hash) route(); else location.hash = hash; },
  async takeLease(takeOver, reason) {
    const lease = await api('POST', '/api/v1/robot/lease', { holder: this.me.name, take_over: takeOver, reason });
    session.lease = { lease_id: lease.lease_id, holder: lease.holder };
    heartbeat.start(lease.lease_id);
    clearAlert('lease');
    emit('lease');
  },
  async releaseLease() {
    const lease = session.lease;
    heartbeat.stop();
    session.lease = null;
    clearAlert('heartbeat');
    emit('lease');
    if (lease) await api('DELETE', '/api/v1/robot/lease', { lease_id: lease.lease_id });
  },
  /** The server said this page's lease is gone (taken over, or the server restarted). */
  leaseLost(err) {
    heartbeat.stop();
    session.lease = null;
    clearAlert('heartbeat');
    const holder = app.state && app.state.lease ? app.state.lease.holder : null;
    showAlert('lease', {
      level: 'danger',
      title: 'You no longer have control of the robot',
      text: holder ? `${holder} has taken control. Your commands no longer reach the robot.` : (err && err.message) || 'Your control lease has ended.',
      next: 'Speak to whoever has control. Take control again only if you must: you will need to give a reason.',
    });
    emit('lease');
  },
};

// --- live connection --------------------------------------------------------------------------

let stream = null;
let lapsed = false;
const heartbeat = new Heartbeat({
  onLeaseLost: (err) => app.leaseLost(err),
  onHealth: (ms) => {
    const limit = app.limits ? app.limits.heartbeat_timeout_ms : 500;
    const moving = app.state && app.state.heartbeat_required;
    if (ms > limit) {
      lapsed = true;
      showAlert('heartbeat', {
        level: 'danger',
        title: 'This tablet has lost contact with the robot',
        text: `No heartbeat has reached the robot for ${(ms / 1000).toFixed(1)} s. ${moving ? 'The robot pauses by itself when it misses its heartbeat for half a second.' : 'Nothing is moving.'}`,
        next: 'Stay with the patient. Check the tablet’s Wi-Fi. When the connection is back, press Resume if the robot paused.',
      });
    } else if (lapsed) {
      lapsed = false;
      clearAlert('heartbeat');
      if (app.state && app.state.phase === 'paused') {
        showAlert('paused', {
          level: 'warning',
          title: 'The connection is back; the robot paused itself',
          text: 'It paused because it missed this tablet’s heartbeat.',
          next: 'Check on the patient, then press Resume to go on, or Abort.',
        });
      }
    }
  },
});

function onState(st) {
  app.state = st;
  const fault = st.fault;
  if (fault && FAULT_HOLDS.includes(st.phase)) {
    showAlert('fault', {
      level: 'danger',
      title: `${words(FAULT_WORDS, fault.code)}${fault.rod ? ` (rod ${fault.rod})` : ''}. ${HOLD_WORDS[st.phase]}`,
      text: capital(fault.advice || ''),
      next: FAULT_NEXT[st.phase],
    });
  } else {
    clearAlert('fault');
  }
  if (st.phase !== 'paused') clearAlert('paused');
  if (st.phase === 'emergency_stopped') clearAlert('estop-failed');
  // The records cannot be written: the robot keeps its safety records in memory and starts no
  // new motion until they can be written again.
  const storage = st.storage_fault;
  if (storage) {
    showAlert('storage', {
      level: 'danger',
      title: 'The robot cannot save its records. It will not start any new movement.',
      text: `Stop and pause still work. ${storage.held_safety_records} safety records are kept in memory until the storage works again (since ${storage.since}).`,
      next: 'Call an engineer to check the robot’s storage. When it works again the robot saves everything and can go on.',
    });
  } else {
    clearAlert('storage');
  }
  emit('state', st);
}

function startLive() {
  if (stream || !app.can('GET', '/api/v1/robot/events')) return;
  stream = new EventStream({
    state: onState,
    telemetry: (x) => emit('telemetry', x),
    pressure: (x) => emit('pressure', x),
    refused: (status) => { if (status === 401) signOut('Your sign-in is no longer valid: sign in again.'); },
    connection: (up) => {
      if (up) clearAlert('connection');
      else {
        showAlert('connection', {
          level: 'danger',
          title: 'Connection to the robot lost',
          text: 'The live view has stopped updating. If the robot was moving, it pauses by itself within half a second.',
          next: 'Stay with the patient. The tablet keeps trying to reconnect; if it does not come back, use the red stop button on the robot itself.',
        });
      }
    },
  });
  const lease = session.lease;
  if (lease && app.can('POST', '/api/v1/robot/heartbeat')) heartbeat.start(lease.lease_id);
}

function stopLive() {
  if (stream) stream.stop();
  stream = null;
  heartbeat.stop();
}

// --- the emergency stop -----------------------------------------------------------------------

/** Roles that operate the robot see the stop on every screen; see docs/WEBAPP.md. */
function renderEstop() {
  estopSlot.replaceChildren();
  if (!(app.can('POST', '/api/v1/robot/emergency-stop') && app.can('POST', '/api/v1/robot/lease'))) {
    document.body.classList.remove('has-estop');
    return;
  }
  document.body.classList.add('has-estop');
  const btn = h('button', { type: 'button', class: 'estop', 'data-testid': 'estop', 'aria-label': 'Emergency stop' },
    h('span', { class: 'estop-big' }, 'STOP'), h('span', { class: 'estop-small' }, 'Emergency'));
  btn.addEventListener('click', async () => {
    btn.classList.add('pressed');
    // A busy loop (503) or a dropped request is worth another try at once.
    let lastError = null;
    for (let attempt = 0; attempt < 3; attempt++) {
      try {
        await api('POST', '/api/v1/robot/emergency-stop', { reason: 'emergency stop button in the web app' }, { timeoutMs: 3000 });
        lastError = null;
        break;
      } catch (err) {
        lastError = err;
        if (!(err instanceof ApiError) || !(err.status === 0 || err.status === 503)) break;
      }
    }
    btn.classList.remove('pressed');
    if (lastError) {
      showAlert('estop-failed', {
        level: 'danger',
        title: 'The emergency stop did not reach the robot',
        text: lastError.message,
        next: 'Press the red stop button on the robot itself now.',
      });
    }
  });
  estopSlot.append(btn);
}

// --- sign-in and navigation -------------------------------------------------------------------

function signInScreen(message) {
  const form = h('form', { class: 'signin panel', novalidate: true, 'data-testid': 'signin-form' },
    h('h1', { tabindex: -1 }, 'Sign in'),
    h('p', {}, FLEET
      ? 'Sign in with your fleet reviewer token. Your administrator creates it with “nursebot fleet token create --role reviewer”.'
      : 'Sign in with your access token. Your administrator creates it with “nursebot token create”.'),
    field({ id: 'token', field: 'token', label: 'Access token', type: 'password', autocomplete: 'off', spellcheck: 'false', required: true }),
    h('p', { class: 'form-error', 'aria-live': 'polite' }),
    h('button', { type: 'submit', class: 'btn btn-primary btn-big', 'data-testid': 'signin' }, 'Sign in'));
  main.replaceChildren(form);
  if (message) showError(form, { field: 'token', message });
  form.addEventListener('submit', async (e) => {
    e.preventDefault();
    clearErrors(form);
    const token = form.querySelector('#token').value.trim();
    if (!token) { showError(form, { field: 'token', message: 'Enter your access token.' }); return; }
    session.token = token;
    try {
      await boot();
      app.go(home());
    } catch (err) {
      session.token = '';
      showError(form, {
        field: 'token',
        message: err.status === 401 ? 'This token is not valid (or was revoked). Check it and try again.' : err.message,
      });
    }
  });
  form.querySelector('#token').focus();
}

/** The first screen of a role. */
function home() {
  if (app.can('POST', '/api/v1/robot/transfers') && app.can('GET', '/api/v1/patients')) {
    const phase = app.state ? app.state.phase : 'idle';
    return ['idle', 'completed', 'aborted', 'recovered'].includes(phase) ? '#/setup' : '#/live';
  }
  if (app.can('POST', '/api/v1/robot/lease')) return '#/live';
  return '#/history';
}

/** The screens, each with who may see it. */
const SCREENS = [
  { path: 'setup', label: 'New transfer', may: () => app.can('POST', '/api/v1/robot/transfers') && app.can('GET', '/api/v1/patients'), render: (p) => setupScreen(app, main, p) },
  { path: 'live', label: 'Live', may: () => app.can('POST', '/api/v1/robot/lease'), render: () => liveScreen(app, main) },
  { path: 'history', label: 'History', may: () => app.can('GET', '/api/v1/transfers'), render: (p) => historyScreen(app, main, p) },
  { path: 'report', label: 'Comfort report', may: () => app.can('GET', '/api/v1/reports/comfort'), render: (p) => reportScreen(app, main, p) },
  { path: 'robots', label: 'Robots', may: () => app.can('GET', '/api/v1/fleet/overview'), render: () => fleetScreen(app, main) },
  { path: 'survey', label: null, may: () => app.can('POST', '/api/v1/transfers/{id}/survey'), render: (p, id) => surveyScreen(app, main, id) },
  { path: 'transfer', label: null, may: () => app.can('GET', '/api/v1/transfers/{id}'), render: (p, id) => transferScreen(app, main, id, p) },
];

function renderChrome() {
  const signedIn = !!app.me;
  signOutBtn.hidden = !signedIn;
  who.textContent = signedIn ? `${app.me.name} · ${app.me.role}` : '';
  nav.replaceChildren(...(signedIn ? SCREENS.filter((s) => s.label && s.may()).map((s) =>
    h('a', { href: `#/${s.path}`, 'data-nav': s.path }, s.label)) : []));
  renderEstop();
}

let destroy = () => {};
function route() {
  destroy();
  destroy = () => {};
  if (!app.me) { signInScreen(); return; }
  const [path, q] = location.hash.replace(/^#\/?/, '').split('?');
  const [name, id] = path.split('/');
  const screen = SCREENS.find((s) => s.path === name && s.may());
  if (!screen || ((name === 'survey' || name === 'transfer') && !/^\d+$/.test(id || ''))) {
    location.replace(home());
    return;
  }
  for (const a of nav.children) {
    if (a.dataset.nav === name) a.setAttribute('aria-current', 'page'); else a.removeAttribute('aria-current');
  }
  destroy = screen.render(new URLSearchParams(q || ''), id) || (() => {});
  const heading = main.querySelector('h1');
  if (heading && document.activeElement === document.body) heading.focus({ preventScroll: true });
}

/** Reads who the token belongs to and the limits; starts the live connection for operators. */
async function boot() {
  const me = await api('GET', '/api/v1/me');
  app.me = me;
  app.allowed = new Set(me.allowed);
  // The fleet has no robot of its own: no limits, no state, no event stream.
  if (app.can('GET', '/api/v1/robot/limits')) app.limits = await api('GET', '/api/v1/robot/limits');
  if (app.can('GET', '/api/v1/robot/state')) {
    try { app.state = await api('GET', '/api/v1/robot/state'); } catch { /* the stream brings it */ }
  }
  renderChrome();
  if (app.can('POST', '/api/v1/robot/lease')) startLive();
}

function signOut(message) {
  stopLive();
  const lease = session.lease;
  if (lease && session.token) api('DELETE', '/api/v1/robot/lease', { lease_id: lease.lease_id }).catch(() => {});
  session.clear();
  app.me = null;
  app.allowed = new Set();
  app.state = null;
  clearAllAlerts();
  renderChrome();
  destroy();
  destroy = () => {};
  history.replaceState(null, '', '#/signin');
  signInScreen(message);
}

if (FLEET) {
  document.title = 'nursebot fleet';
  document.querySelector('.brand').textContent = 'nursebot fleet';
}

setUnauthorizedHandler(() => { if (app.me) signOut('Your sign-in is no longer valid: sign in again.'); });
signOutBtn.addEventListener('click', () => signOut());
window.addEventListener('hashchange', route);

(async () => {
  if (session.token) {
    try { await boot(); } catch (err) {
      if (err.status !== 401) {
        showAlert('connection', FLEET
          ? { level: 'danger', title: 'The fleet server cannot be reached', text: err.message, next: 'Check this device’s network connection, then reload the page.' }
          : { level: 'danger', title: 'The robot’s server cannot be reached', text: err.message, next: 'Check the tablet’s network connection, then reload the page.' });
      }
      session.token = '';
    }
  }
  renderChrome();
  if (app.me && (!location.hash || location.hash === '#/signin')) location.replace(home());
  route();
})();
