// The nurse's screens: setting up a transfer (patient, surfaces, the planner's verdict, the
// lease, start), watching it live with its controls, and the comfort survey afterwards. A control
// is built only when the role may use it, and enabled only in the phases where the robot takes it.

import { api, ApiError, session } from './api.js';
import {
  h, field, showError, clearErrors, numberValue, words, capital, fmt,
  PHASE_WORDS, STAGES, LEVELS, SURVEY_STAGES,
} from './ui.js';
import { ForceChart, Gauge, HeatMap, PositionTrack } from './live.js';

/** Phases in which pause, resume and abort are offered (the server has the last word). */
const PAUSABLE = ['approach', 'lift', 'steady_transport', 'lower', 'recovering'];
const RESUMABLE = ['paused', 'held'];
const ABORTABLE = ['approach', 'awaiting_sling', 'lift', 'steady_transport', 'lower', 'paused', 'held'];
/** Phases after which the transfer is over. */
const FINISHED = ['completed', 'aborted', 'recovered'];

/** What the nurse does next in each phase. */
const NEXT_STEP = {
  idle: 'Set up a transfer, or wait for one to start.',
  approach: 'The robot is driving to the patient. Keep the way clear.',
  awaiting_sling: 'Fit the sling around the patient and check the straps, then press “Sling fitted”.',
  lift: 'The patient is being lifted and leaned back. Stay beside them.',
  steady_transport: 'The patient is being carried. Keep the way clear.',
  lower: 'The patient is being lowered onto the destination.',
  paused: 'The robot is paused and holding. Press Resume to go on, or Abort.',
  aborting: 'The robot is going back along its path.',
  abort_hold: 'The robot holds the patient. Bring a surface within reach and lower onto it.',
  held: 'The robot holds the patient still. Resume if it is safe, or recover (a slow lowering).',
  emergency_stopped: 'The robot is stopped and braked. When it is safe, press “Release emergency stop”.',
  recovering: 'The robot is lowering the patient slowly.',
  recovery_required: 'A patient may be in the sling from before a restart: recover onto a surface within reach.',
  completed: 'The patient is on the destination. Remove the sling, then take the comfort survey.',
  aborted: 'The transfer was aborted; the patient is back on the seat.',
  recovered: 'The patient was lowered. Check on them before anything else.',
};

/** Radio buttons as large tiles: options [[value, label]]. */
function tiles(name, options, checked, { legend, testid } = {}) {
  return h('fieldset', { class: 'tiles', 'data-field': name, 'data-testid': testid },
    h('legend', {}, legend),
    h('div', { class: 'tile-row' }, options.map(([value, label]) => {
      const id = `${name}-${value}`;
      return h('span', { class: 'tile' },
        h('input', { type: 'radio', id, name, value, checked: value === checked }),
        h('label', { for: id }, label));
    })),
    h('p', { class: 'error', 'aria-live': 'polite' }));
}

function checkedValue(root, name) {
  const el = root.querySelector(`input[name="${name}"]:checked`);
  return el ? el.value : null;
}

// --- setup ------------------------------------------------------------------------------------

/** The setup screen: patient, surfaces, the planner's verdict, the lease, start. */
export function setupScreen(app, main) {
  const L = app.limits;
  const p = L.patient;
  let patients = [];
  let chosen = null;
  let verdict = null;
  let planSeq = 0;

  // 1. The patient.
  const list = h('div', { class: 'patient-list', 'data-testid': 'patient-list', role: 'radiogroup', 'aria-labelledby': 'patient-legend' });
  const addForm = h('form', { class: 'add-patient', novalidate: true, 'aria-labelledby': 'add-h' },
    h('h3', { id: 'add-h' }, 'Add a patient'),
    field({ id: 'ward-code', field: 'ward_code', label: 'Ward code', hint: `Letters, digits, “-” or “_”, up to ${p.ward_code_max}. No names.`, required: true, maxlength: p.ward_code_max, autocomplete: 'off', autocapitalize: 'characters' }),
    h('div', { class: 'field-row' },
      field({ id: 'height', field: 'height_mm', label: 'Height (mm)', hint: `${p.height_min_mm}–${p.height_max_mm} mm`, type: 'number', inputmode: 'numeric', min: p.height_min_mm, max: p.height_max_mm, step: 1, required: true }),
      field({ id: 'weight', field: 'weight_kg', label: 'Weight (kg)', hint: `${p.weight_min_kg}–${p.weight_max_kg} kg`, type: 'number', inputmode: 'decimal', min: p.weight_min_kg, max: p.weight_max_kg, step: 0.1, required: true })),
    h('p', { class: 'form-error', 'aria-live': 'polite' }),
    h('button', { type: 'submit', class: 'btn', 'data-testid': 'add-patient' }, 'Add patient'));

  // 2. The surfaces.
  const kinds = L.surfaces.map((sf) => [sf.kind, capital(sf.kind)]);
  function surfacePicker(key, legend, kind) {
    const box = h('div', { class: 'surface', 'data-field': key });
    const seat = field({ id: `${key}-seat`, field: `${key}.seat_height_mm`, label: 'Seat height (mm)', type: 'number', inputmode: 'numeric', step: 1 });
    const input = seat.querySelector('input');
    const hint = h('p', { class: 'hint', id: `${key}-seat-hint` });
    input.setAttribute('aria-describedby', `${key}-seat-hint ${key}-seat-error`);
    seat.querySelector('label').after(hint);
    const setKind = (k) => {
      const r = L.surfaces.find((sf) => sf.kind === k);
      input.min = r.min_mm; input.max = r.max_mm; input.value = r.default_mm;
      hint.textContent = `${r.min_mm}–${r.max_mm} mm for a ${k}`;
    };
    const group = tiles(`${key}-kind`, kinds, kind, { legend, testid: `${key}-kind` });
    group.setAttribute('data-field', `${key}.kind`);
    group.addEventListener('change', (e) => { setKind(e.target.value); replan(); });
    input.addEventListener('change', replan);
    box.append(group, seat);
    setKind(kind);
    const setSeat = (mm) => { input.value = mm; replan(); };
    return { box, kind: () => checkedValue(group, `${key}-kind`), seat: () => numberValue(input), setSeat };
  }
  const from = surfacePicker('from', 'From: where the patient sits now', 'chair');
  const to = surfacePicker('to', 'To: where the patient goes', 'bed');
  const distance = field({ id: 'distance', field: 'distance_m', label: 'Distance between them (m)', hint: `0–${L.distance_max_m} m`, type: 'number', inputmode: 'decimal', min: 0, max: L.distance_max_m, step: 0.1, value: L.distance_default_m });
  distance.querySelector('input').addEventListener('change', replan);
  const verdictBox = h('div', { class: 'verdict', 'data-testid': 'plan-verdict', 'aria-live': 'polite' }, 'Choose a patient to see the plan.');
  const planForm = h('form', { class: 'plan-form', novalidate: true },
    from.box, to.box, distance, h('p', { class: 'form-error', 'aria-live': 'polite' }));
  planForm.addEventListener('submit', (e) => e.preventDefault());

  // 3. Control and start.
  const leaseBox = h('div', { class: 'lease', 'data-testid': 'lease-status', 'aria-live': 'polite' });
  const startError = h('p', { class: 'form-error', role: 'alert' });
  const startBtn = h('button', { type: 'button', class: 'btn btn-primary btn-big', 'data-testid': 'start-transfer', 'data-control': 'start', disabled: true, onclick: start }, 'Start transfer');
  const startHint = h('p', { class: 'hint', id: 'start-hint' });
  startBtn.setAttribute('aria-describedby', 'start-hint');

  main.replaceChildren(
    h('h1', { tabindex: -1 }, 'New transfer'),
    h('div', { class: 'setup-grid' },
      h('section', { class: 'panel', 'aria-labelledby': 'patient-h' },
        h('h2', { id: 'patient-h' }, '1. Patient'),
        h('p', { id: 'patient-legend', class: 'hint' }, 'Choose the patient, or add one.'),
        list, addForm),
      h('section', { class: 'panel', 'aria-labelledby': 'surfaces-h' },
        h('h2', { id: 'surfaces-h' }, '2. From and to'), planForm),
      h('section', { class: 'panel', 'aria-labelledby': 'start-h' },
        h('h2', { id: 'start-h' }, '3. Check and start'), verdictBox, leaseBox, startHint, startBtn, startError)));

  function renderPatients() {
    if (!patients.length) {
      list.replaceChildren(h('p', { class: 'muted' }, 'No patients yet: add one below.'));
      return;
    }
    list.replaceChildren(...patients.slice().reverse().map((pt) => {
      const id = `patient-${pt.id}`;
      const input = h('input', { type: 'radio', name: 'patient', id, value: pt.id, checked: chosen === pt.id });
      input.addEventListener('change', () => { chosen = pt.id; replan(); update(); });
      return h('span', { class: 'tile tile-wide' }, input,
        h('label', { for: id }, h('strong', {}, pt.ward_code), ` · ${fmt(pt.height_mm)} mm · ${fmt(pt.weight_kg, 1)} kg`));
    }));
  }

  async function loadPatients() {
    try {
      patients = (await api('GET', '/api/v1/patients')).patients;
      renderPatients();
    } catch (err) {
      list.replaceChildren(h('p', { class: 'error' }, err.message));
    }
  }

  addForm.addEventListener('submit', async (e) => {
    e.preventDefault();
    clearErrors(addForm);
    const body = {
      ward_code: addForm.querySelector('#ward-code').value.trim(),
      height_mm: numberValue(addForm.querySelector('#height')),
      weight_kg: numberValue(addForm.querySelector('#weight')),
    };
    try {
      const created = await api('POST', '/api/v1/patients', body);
      patients.push(created);
      chosen = created.id;
      addForm.reset();
      renderPatients();
      replan();
      update();
    } catch (err) {
      showError(addForm, err);
    }
  });

  function planBody() {
    const d = numberValue(distance.querySelector('input'));
    return {
      patient_id: chosen,
      from: { kind: from.kind(), seat_height_mm: from.seat() },
      to: { kind: to.kind(), seat_height_mm: to.seat() },
      distance_m: d,
    };
  }

  async function replan() {
    verdict = null;
    update();
    if (chosen === null) return;
    const seq = ++planSeq;
    verdictBox.className = 'verdict';
    verdictBox.textContent = 'Asking the planner…';
    clearErrors(planForm);
    try {
      const v = await api('POST', '/api/v1/robot/plan', planBody());
      if (seq !== planSeq) return;
      verdict = v;
      if (v.feasible) {
        verdictBox.className = 'verdict verdict-ok';
        verdictBox.replaceChildren(
          h('p', { class: 'verdict-title' }, `The robot can do this transfer: about ${Math.round(v.duration_s)} s of motion.`),
          h('ul', {}, v.stages.map((st) => h('li', {}, `${capital(words(PHASE_WORDS, st.name))}: ${Math.round(st.duration_s)} s`))),
          h('p', { class: 'hint' }, 'Nothing moves until you press Start.'));
      } else {
        verdictBox.className = 'verdict verdict-no';
        // The planner's own answer to "what would work": the nearest seat height it can serve.
        const a = v.seat_advice;
        const picker = a ? (a.surface === 'from' ? from : to) : null;
        verdictBox.replaceChildren(
          h('p', { class: 'verdict-title' }, 'The robot cannot do this transfer.'),
          a ? h('p', { class: 'verdict-advice', 'data-testid': 'seat-advice' }, capital(a.message) + '.') : null,
          a ? h('button', { type: 'button', class: 'btn', 'data-testid': 'use-seat-advice', onclick: () => picker.setSeat(Math.round(a.seat_mm)) },
            `Use ${Math.round(a.seat_mm)} mm for the ${a.surface === 'from' ? 'seat' : 'destination'}`) : null,
          h('p', { class: 'hint' }, v.reason || ''),
          h('p', { class: 'hint' }, a ? 'Or change the other surface or the distance.' : 'Change the seat heights or the distance.'));
      }
    } catch (err) {
      if (seq !== planSeq) return;
      verdictBox.className = 'verdict verdict-no';
      verdictBox.textContent = 'No plan: ' + showError(planForm, err);
    }
    update();
  }

  const leaseView = leasePanel(app, leaseBox, () => update());

  function update() {
    leaseView.render();
    const mine = !!session.lease;
    const phase = app.state ? app.state.phase : null;
    const ready = phase === null || ['idle', 'completed', 'aborted', 'recovered'].includes(phase);
    const why = chosen === null ? 'Choose a patient first.'
      : !verdict ? 'Waiting for the planner’s verdict.'
        : !verdict.feasible ? 'The planner refused this transfer.'
          : !mine ? 'Take control of the robot first.'
            : !ready ? `The robot is busy (${words(PHASE_WORDS, phase).toLowerCase()}).`
              : 'Ready: the robot starts by driving to the patient.';
    startHint.textContent = why;
    startBtn.disabled = !(chosen !== null && verdict && verdict.feasible && mine && ready);
  }

  async function start() {
    startError.textContent = '';
    const lease = session.lease;
    if (!lease) return;
    startBtn.disabled = true;
    const body = { lease_id: lease.lease_id, ...planBody() };
    try {
      const started = await api('POST', '/api/v1/robot/transfers', body);
      session.transfer = {
        id: started.transfer_id,
        from: body.from,
        to: body.to,
        distance_m: body.distance_m ?? L.distance_default_m,
        chassis_start_m: app.state && typeof app.state.chassis_m === 'number' ? app.state.chassis_m : 0,
      };
      app.go('#/live');
    } catch (err) {
      if (err instanceof ApiError && err.code === 'no_lease') app.leaseLost(err);
      startError.textContent = showError(planForm, err);
      update();
    }
  }

  loadPatients();
  const off = app.on('state', update);
  const offLease = app.on('lease', update);
  update();
  return () => { off(); offLease(); };
}

/**
 * The lease panel: who holds control, "Take control" when nobody does, and a take-over that
 * needs a reason when someone else does. `changed` runs after the lease changes.
 */
export function leasePanel(app, box, changed) {
  let takingOver = false;
  const reason = field({ id: 'takeover-reason', field: 'reason', label: 'Reason for taking over', hint: 'Required; it is recorded with your name.', maxlength: 500, autocomplete: 'off' });
  const form = h('form', { class: 'takeover', novalidate: true },
    reason, h('p', { class: 'form-error', 'aria-live': 'polite' }),
    h('div', { class: 'btn-row' },
      h('button', { type: 'submit', class: 'btn btn-warn', 'data-control': 'takeover', 'data-testid': 'confirm-takeover' }, 'Take over'),
      h('button', { type: 'button', class: 'btn', onclick: () => { takingOver = false; render(); } }, 'Cancel')));
  form.addEventListener('submit', async (e) => {
    e.preventDefault();
    clearErrors(form);
    const text = form.querySelector('#takeover-reason').value.trim();
    if (!text) { showError(form, { field: 'reason', message: 'Say why you are taking over: it is recorded.' }); return; }
    try { await app.takeLease(true, text); takingOver = false; render(); changed(); } catch (err) { showError(form, err); }
  });
  const errorSlot = h('p', { class: 'form-error', role: 'alert' });
  const status = h('p', { class: 'lease-line' });
  const actions = h('div', { class: 'btn-row' });
  box.replaceChildren(status, actions, errorSlot);

  async function take() {
    errorSlot.textContent = '';
    try { await app.takeLease(false, ''); changed(); } catch (err) {
      if (err.code === 'no_lease') { takingOver = true; render(); }
      errorSlot.textContent = err.message;
    }
  }
  async function release() {
    errorSlot.textContent = '';
    try { await app.releaseLease(); changed(); } catch (err) { errorSlot.textContent = err.message; }
  }

  let shown = '';
  function render() {
    const st = app.state;
    const holder = st && st.lease ? st.lease.holder : null;
    const mine = !!session.lease;
    const key = [mine, holder, takingOver].join('|');
    if (mine) {
      status.textContent = 'You have control of the robot. This page keeps it alive while open.';
      status.className = 'lease-line lease-mine';
    } else if (holder) {
      status.textContent = `${holder} has control (for ${fmt(st.lease.held_for_s)} s).`;
      status.className = 'lease-line lease-other';
    } else {
      status.textContent = 'Nobody has control of the robot.';
      status.className = 'lease-line';
    }
    if (key === shown) return;
    shown = key;
    if (mine) {
      actions.replaceChildren(h('button', { type: 'button', class: 'btn', 'data-control': 'release-lease', 'data-testid': 'release-lease', onclick: release }, 'Give up control'));
    } else if (holder && takingOver) {
      actions.replaceChildren(form);
      form.querySelector('#takeover-reason').focus();
    } else if (holder) {
      actions.replaceChildren(h('button', { type: 'button', class: 'btn btn-warn', 'data-control': 'takeover', 'data-testid': 'take-over', onclick: () => { takingOver = true; render(); } }, 'Take over control…'));
    } else {
      actions.replaceChildren(h('button', { type: 'button', class: 'btn btn-primary', 'data-control': 'take-lease', 'data-testid': 'take-lease', onclick: take }, 'Take control'));
    }
  }
  return { render };
}

// --- live -------------------------------------------------------------------------------------

/** The live transfer: stage and progress, gauge, force chart, heat map, position, controls. */
export function liveScreen(app, main) {
  const L = app.limits;
  const can = (route) => app.can('POST', route);
  const phaseEl = h('p', { class: 'phase', 'data-testid': 'phase', 'aria-live': 'polite' }, '…');
  const nextEl = h('p', { class: 'next-step', 'data-testid': 'next-step' });
  const strip = h('ol', { class: 'stages', 'aria-label': 'Transfer stages' },
    STAGES.map(([key, label]) => h('li', { 'data-stage': key }, label)));
  const bar = h('div', { class: 'progress-bar' });
  const progress = h('div', { class: 'progress', role: 'progressbar', 'aria-label': 'Progress of the current motion', 'aria-valuemin': 0, 'aria-valuemax': 100, 'aria-valuenow': 0, 'data-testid': 'progress' }, bar);
  const progressText = h('span', { class: 'progress-text' }, '0 %');
  const transferEl = h('p', { class: 'muted', 'data-testid': 'live-transfer' });

  const gauge = new Gauge(L.body_angle_min_deg, L.body_angle_max_deg);
  const chart = new ForceChart(L.rod_force_max_n);
  const heat = new HeatMap(L.pressure_rows, L.pressure_cols);
  const track = new PositionTrack(L.approach_distance_m);
  const t = session.transfer;
  if (t) track.setPlan(t.chassis_start_m || 0, t.distance_m || 0);

  // The controls, built only for a role that may command the robot.
  const controls = h('div', { class: 'controls', role: 'group', 'aria-label': 'Robot controls' });
  const commandError = h('p', { class: 'form-error', role: 'alert', 'data-testid': 'command-error' });
  const buttons = {};
  function control(key, label, route, cls, testid) {
    if (!can(route)) return null;
    const b = h('button', { type: 'button', class: `btn ${cls}`, 'data-control': key, 'data-testid': testid, onclick: () => command(route, b) }, label);
    buttons[key] = b;
    return b;
  }
  const leaseBox = h('div', { class: 'lease lease-compact', 'data-testid': 'lease-status', 'aria-live': 'polite' });
  const leaseView = can('/api/v1/robot/lease') ? leasePanel(app, leaseBox, () => update()) : null;
  controls.append(...[
    control('confirm', 'Sling fitted: lift', '/api/v1/robot/confirm-sling', 'btn-primary btn-big', 'confirm-sling'),
    control('release', 'Release emergency stop', '/api/v1/robot/release-emergency-stop', 'btn-warn btn-big', 'release-estop'),
    control('pause', 'Pause', '/api/v1/robot/pause', '', 'pause'),
    control('resume', 'Resume', '/api/v1/robot/resume', 'btn-primary', 'resume'),
    control('abort', 'Abort', '/api/v1/robot/abort', 'btn-warn', 'abort'),
  ].filter(Boolean));
  const lowering = h('div', { class: 'lowering', hidden: true });
  const done = h('div', { class: 'done panel', hidden: true, 'data-testid': 'transfer-done' });
  // Each rod's duty-cycle budget left (a transfer that would overrun one is refused) and the
  // weight the rods measured in the sling.
  const dutyEl = h('p', { class: 'muted', 'data-testid': 'rod-duty' });
  // The fleet sync (docs/FLEET.md): what the fleet has not yet received, and when it last did.
  const fleetEl = h('p', { class: 'muted', 'data-testid': 'fleet-sync' });

  main.replaceChildren(
    h('h1', { tabindex: -1, class: 'live-title' }, 'Live transfer'),
    h('section', { class: 'panel status', 'aria-label': 'Status' },
      h('div', { class: 'status-row' },
        h('div', { class: 'status-main' }, phaseEl, nextEl),
        h('div', { class: 'status-side' }, strip, h('div', { class: 'progress-row' }, progress, progressText), transferEl)),
      leaseView ? h('div', { class: 'control-row' }, controls, leaseBox) : null,
      leaseView ? lowering : null,
      leaseView ? commandError : null),
    done,
    h('div', { class: 'live-grid' },
      h('div', { class: 'live-col' },
        h('section', { class: 'panel', 'aria-labelledby': 'gauge-h' }, h('h2', { id: 'gauge-h' }, 'Body angle'), gauge.el),
        h('section', { class: 'panel', 'aria-labelledby': 'track-h' }, h('h2', { id: 'track-h' }, 'Position'), track.el)),
      h('section', { class: 'panel', 'aria-labelledby': 'forces-h' }, h('h2', { id: 'forces-h' }, 'Rod forces'), chart.el, dutyEl, fleetEl),
      h('section', { class: 'panel', 'aria-labelledby': 'heat-h' }, h('h2', { id: 'heat-h' }, 'Back pressure'), heat.el)));

  async function command(route, button, extra) {
    commandError.textContent = '';
    const lease = session.lease;
    if (!lease) { commandError.textContent = 'Take control of the robot first.'; return; }
    if (button) button.disabled = true;
    try {
      await api('POST', route, { lease_id: lease.lease_id, ...(extra || {}) });
    } catch (err) {
      if (err instanceof ApiError && err.code === 'no_lease') app.leaseLost(err);
      commandError.textContent = err.message;
    } finally {
      update();
    }
  }

  let loweringKey = '';
  function renderLowering(phase) {
    const tr = session.transfer;
    const route = phase === 'abort_hold' ? '/api/v1/robot/lower-onto' : '/api/v1/robot/recover';
    const show = ['abort_hold', 'held', 'recovery_required'].includes(phase) && can(route);
    lowering.hidden = !show;
    const key = show ? phase : '';
    if (key === loweringKey) return;
    loweringKey = key;
    if (!show) { lowering.replaceChildren(); return; }
    const verb = phase === 'abort_hold' ? 'Lower onto' : 'Recover onto';
    const targets = tr ? [['the seat', tr.from], ['the destination', tr.to]] : [['a chair', { kind: 'chair' }]];
    lowering.replaceChildren(
      h('p', { class: 'hint' }, phase === 'abort_hold'
        ? 'Bring a surface within the robot’s reach, then lower the patient onto it.'
        : 'A slow, planned lowering onto a surface within reach.'),
      h('div', { class: 'btn-row' }, targets.map(([name, surface]) => h('button', {
        type: 'button', class: 'btn', 'data-control': 'lower', onclick: (e) => command(route, e.currentTarget, { surface: { kind: surface.kind, seat_height_mm: surface.seat_height_mm ?? null } }),
      }, `${verb} ${name} (${surface.kind})`))));
  }

  let lastPhase = null;
  function update() {
    const st = app.state;
    if (leaseView) leaseView.render();
    if (!st) return;
    const phase = st.phase;
    phaseEl.textContent = words(PHASE_WORDS, phase);
    phaseEl.dataset.phase = phase;
    nextEl.textContent = NEXT_STEP[phase] || '';
    const tr = session.transfer;
    const id = st.transfer_id ?? (tr ? tr.id : null);
    transferEl.textContent = id ? `Transfer ${id}` : 'No transfer under way';
    const pct = Math.round((st.progress || 0) * 100);
    bar.style.width = `${pct}%`;
    progress.setAttribute('aria-valuenow', String(pct));
    progressText.textContent = `${pct} %`;
    const current = st.stage || phase;
    let passed = true;
    for (const li of strip.children) {
      const here = li.dataset.stage === current || (li.dataset.stage === 'completed' && phase === 'completed');
      if (here) passed = false;
      li.classList.toggle('current', here);
      li.classList.toggle('passed', passed && !here && !!st.stage);
      if (here) li.setAttribute('aria-current', 'step'); else li.removeAttribute('aria-current');
    }
    gauge.set(st.body_angle_deg, phase);
    track.set(st);
    const duty = (st.rod_duty || []).map((d) => `Rod ${d.rod} ${Math.round(d.left_s)} s`).join(' · ');
    const load = typeof st.measured_load_kg === 'number' ? ` · Weighed in the sling: ${st.measured_load_kg.toFixed(1)} kg` : '';
    dutyEl.textContent = duty ? `Duty budget left: ${duty} (of ${Math.round(st.rod_duty[0].budget_s)} s)${load}` : '';
    const fleet = st.fleet_sync;
    fleetEl.textContent = fleet
      ? `Fleet records: ${fleet.backlog_records + fleet.backlog_telemetry + fleet.backlog_maps} waiting to be sent; last sent ${fleet.last_success_at || 'not yet'}${fleet.last_error ? ' (the fleet cannot be reached now; the robot keeps its records and goes on)' : ''}`
      : '';
    const mine = !!session.lease;
    const set = (key, enabled, visible = true) => {
      const b = buttons[key];
      if (!b) return;
      b.hidden = !visible;
      b.disabled = !(enabled && mine);
    };
    set('confirm', phase === 'awaiting_sling', phase === 'awaiting_sling');
    set('release', phase === 'emergency_stopped', phase === 'emergency_stopped');
    set('pause', PAUSABLE.includes(phase));
    set('resume', RESUMABLE.includes(phase));
    set('abort', ABORTABLE.includes(phase));
    renderLowering(phase);
    if (phase !== lastPhase && phase === 'awaiting_sling' && buttons.confirm) buttons.confirm.focus();
    lastPhase = phase;
    // After the end: the survey, for the transfer this page started.
    const over = FINISHED.includes(phase) && tr && (st.transfer_id === null || st.transfer_id === tr.id);
    done.hidden = !over;
    if (over && !done.dataset.shown) {
      done.dataset.shown = '1';
      const survey = app.can('POST', '/api/v1/transfers/{id}/survey')
        ? h('a', { class: 'btn btn-primary btn-big', href: `#/survey/${tr.id}`, 'data-testid': 'survey-link' }, 'Comfort survey')
        : null;
      done.replaceChildren(
        h('h2', {}, `${words(PHASE_WORDS, phase)}: transfer ${tr.id}`),
        h('p', {}, NEXT_STEP[phase] || ''),
        h('div', { class: 'btn-row' }, survey,
          app.can('POST', '/api/v1/robot/transfers') ? h('a', { class: 'btn', href: '#/setup' }, 'New transfer') : null));
    }
  }

  const offs = [
    app.on('state', update),
    app.on('lease', update),
    app.on('telemetry', (sm) => chart.push(sm.robot_time_s, sm.rod_forces_n || [])),
    app.on('pressure', (m) => heat.set(m)),
  ];
  const onResize = () => { chart.painter.mark(); heat.painter.mark(); };
  window.addEventListener('resize', onResize);
  update();
  return () => { offs.forEach((f) => f()); window.removeEventListener('resize', onResize); };
}

// --- survey -----------------------------------------------------------------------------------

/** The comfort survey of one transfer: a level per stage and overall, and a comment. */
export function surveyScreen(app, main, id) {
  const form = h('form', { class: 'survey', novalidate: true, 'data-testid': 'survey-form' },
    h('p', { class: 'hint' }, 'Ask the patient how each stage felt.'),
    SURVEY_STAGES.map(([key, label]) => {
      const group = tiles(key, LEVELS.map((l) => [l, capital(l)]), null, { legend: label, testid: `survey-${key}` });
      group.classList.add('survey-row');
      return group;
    }),
    h('div', { class: 'survey-end' },
      field({ id: 'comment', field: 'comment', tag: 'textarea', label: 'Comment (optional)', maxlength: 2000, rows: 1 }),
      h('button', { type: 'submit', class: 'btn btn-primary btn-big', 'data-testid': 'submit-survey' }, 'Save the survey')),
    h('p', { class: 'form-error', 'aria-live': 'polite' }));
  const saved = h('div', { class: 'panel saved', hidden: true, 'data-testid': 'survey-saved', role: 'status' });
  main.replaceChildren(h('h1', { tabindex: -1 }, `Comfort survey: transfer ${id}`), form, saved);
  form.addEventListener('submit', async (e) => {
    e.preventDefault();
    clearErrors(form);
    const body = {};
    for (const [key, label] of SURVEY_STAGES) {
      const v = checkedValue(form, key);
      if (!v) { showError(form, { field: key, message: `Choose a level for “${label}”.` }); return; }
      body[key] = v;
    }
    body.comment = form.querySelector('#comment').value;
    try {
      await api('POST', `/api/v1/transfers/${id}/survey`, body);
      form.hidden = true;
      saved.hidden = false;
      saved.replaceChildren(h('h2', {}, 'Thank you: the survey is saved.'),
        h('div', { class: 'btn-row' },
          app.can('POST', '/api/v1/robot/transfers') ? h('a', { class: 'btn btn-primary', href: '#/setup' }, 'New transfer') : null,
          app.can('GET', '/api/v1/transfers/{id}') ? h('a', { class: 'btn', href: `#/transfer/${id}` }, 'See the transfer') : null));
      saved.querySelector('h2').focus?.();
    } catch (err) {
      showError(form, err);
    }
  });
  return () => {};
}
