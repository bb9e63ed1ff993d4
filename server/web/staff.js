// The staff's screens, for every role that reads the records: the transfer history with filters
// and paging, one transfer's page (stages, faults, survey, the rod-force and pressure figures the
// server renders), the comfort report, and the CSV exports. Nothing here commands the robot. On
// the fleet the same screens read every robot's records: the history has a robot column and a
// robot filter, a transfer is opened with its robot (`#/transfer/ID?robot=R`), and the figures the
// fleet does not render are left out.

import { api, download, query } from './api.js';
import {
  h, field, showError, clearErrors, words, capital, fmt, when, inlineSvg,
  OUTCOME_WORDS, FAULT_WORDS, PHASE_WORDS, LEVELS, SURVEY_STAGES,
} from './ui.js';

/** Transfers per history page (ours: a tablet screen's worth). */
const PAGE_SIZE = 20;
/** This device's time zone, as the filters and the times in the tables use it. */
const ZONE = Intl.DateTimeFormat().resolvedOptions().timeZone || 'local time';
const OUTCOMES = ['completed', 'aborted', 'held', 'recovered', 'interrupted', 'refused', 'in_progress'];

/**
 * The start of a YYYY-MM-DD date in this device's time zone (plus `days`), as the RFC 3339 UTC
 * instant the API filters on: the filters are local dates, as the times in the table are.
 */
function localDayStart(date, days = 0) {
  const m = /^(\d{4})-(\d{2})-(\d{2})$/.exec(date || '');
  if (!m) return date;
  return new Date(Number(m[1]), Number(m[2]) - 1, Number(m[3]) + days).toISOString();
}

/** The filter's query for the API from the screen's own parameters. */
function apiFilter(p) {
  return {
    patient_id: p.get('patient_id') || '',
    since: p.get('since') ? localDayStart(p.get('since')) : '',
    // The day after, so "to" includes the whole day.
    until: p.get('until') ? localDayStart(p.get('until'), 1) : '',
    outcome: p.get('outcome') || '',
    robot: p.get('robot') || '',
  };
}

/** The robot's patients by id; none on the fleet (each robot's patient ids are its own). */
async function patientsById(app) {
  if (!app.can('GET', '/api/v1/patients')) return new Map();
  try {
    const { patients } = await api('GET', '/api/v1/patients');
    return new Map(patients.map((p) => [p.id, p]));
  } catch {
    return new Map();
  }
}

/** The fleet's robot ids, for the robot filter; null on a robot. */
async function robotIds(app) {
  if (!app.can('GET', '/api/v1/fleet/robots')) return null;
  try {
    const { robots } = await api('GET', '/api/v1/fleet/robots');
    return robots.map((r) => r.robot_id);
  } catch {
    return [];
  }
}

/**
 * The filter form (robot on the fleet, patient, date range, outcome); `apply(params)` runs on
 * submit. `robots` (the fleet's robot ids) adds the robot filter, and the patient becomes the id
 * on its robot.
 */
function filterForm(params, patients, apply, { outcome = true, robots = null } = {}) {
  const robotField = robots ? h('div', { class: 'field', 'data-field': 'robot' }, h('label', { for: 'f-robot' }, 'Robot'),
    h('select', { id: 'f-robot', name: 'robot' }, h('option', { value: '' }, 'All robots'),
      [...new Set([...robots, params.get('robot')].filter(Boolean))].map((r) => h('option', { value: r, selected: r === params.get('robot') }, r))),
    h('p', { class: 'error' })) : null;
  const patientField = robots
    ? field({ id: 'f-patient', field: 'patient_id', label: 'Patient (id on its robot)', type: 'number', min: 1, step: 1, inputmode: 'numeric', value: params.get('patient_id') || '' })
    : h('div', { class: 'field', 'data-field': 'patient_id' }, h('label', { for: 'f-patient' }, 'Patient'),
      h('select', { id: 'f-patient', name: 'patient_id' },
        h('option', { value: '' }, 'All patients'),
        [...patients.values()].map((p) => h('option', { value: p.id, selected: String(p.id) === params.get('patient_id') }, `${p.ward_code} (${p.id})`))),
      h('p', { class: 'error' }));
  const form = h('form', { class: 'filters', novalidate: true, 'aria-label': 'Filters' },
    robotField,
    patientField,
    field({ id: 'f-since', field: 'since', label: `From (date, ${ZONE})`, type: 'date', value: params.get('since') || '' }),
    field({ id: 'f-until', field: 'until', label: `To (date, ${ZONE}, inclusive)`, type: 'date', value: params.get('until') || '' }),
    outcome ? h('div', { class: 'field', 'data-field': 'outcome' }, h('label', { for: 'f-outcome' }, 'Outcome'),
      h('select', { id: 'f-outcome', name: 'outcome' }, h('option', { value: '' }, 'Any outcome'),
        OUTCOMES.map((o) => h('option', { value: o, selected: o === params.get('outcome') }, words(OUTCOME_WORDS, o)))),
      h('p', { class: 'error' })) : null,
    h('div', { class: 'filter-actions' },
      h('button', { type: 'submit', class: 'btn btn-primary', 'data-testid': 'apply-filters' }, 'Apply'),
      h('button', { type: 'button', class: 'btn', onclick: () => apply(new URLSearchParams()) }, 'Clear')),
    h('p', { class: 'form-error', 'aria-live': 'polite' }));
  form.addEventListener('submit', (e) => {
    e.preventDefault();
    const next = new URLSearchParams();
    for (const [k, sel] of [['robot', '#f-robot'], ['patient_id', '#f-patient'], ['since', '#f-since'], ['until', '#f-until'], ['outcome', '#f-outcome']]) {
      const el = form.querySelector(sel);
      if (el && el.value) next.set(k, el.value);
    }
    apply(next);
  });
  return form;
}

// --- history ----------------------------------------------------------------------------------

export function historyScreen(app, main, params) {
  const offset = Math.max(0, Number(params.get('offset')) || 0);
  const table = h('div', { class: 'table-box', 'aria-live': 'polite' }, h('p', { class: 'muted' }, 'Loading…'));
  const pager = h('nav', { class: 'pager', 'aria-label': 'Pages' });
  const exportError = h('p', { class: 'form-error', role: 'alert' });
  const go = (p) => app.go('#/history' + (p.toString() ? '?' + p.toString() : ''));
  const filtersSlot = h('div', {});
  const exportBtn = app.can('GET', '/api/v1/surveys.csv')
    ? h('button', { type: 'button', class: 'btn', 'data-testid': 'export-surveys', onclick: async () => {
      exportError.textContent = '';
      try { await download('/api/v1/surveys.csv' + query(apiFilter(params)), 'surveys.csv'); } catch (err) { exportError.textContent = err.message; }
    } }, 'Survey history (CSV)') : null;
  main.replaceChildren(
    h('h1', { tabindex: -1 }, 'Transfer history'),
    filtersSlot,
    table, pager,
    h('div', { class: 'btn-row' }, exportBtn), exportError);

  (async () => {
    const [patients, robots] = await Promise.all([patientsById(app), robotIds(app)]);
    const form = filterForm(params, patients, go, { robots });
    filtersSlot.replaceChildren(form);
    let page;
    try {
      page = await api('GET', '/api/v1/transfers' + query({ ...apiFilter(params), limit: PAGE_SIZE, offset }));
    } catch (err) {
      table.replaceChildren(h('p', { class: 'error' }, showError(form, err)));
      return;
    }
    if (!page.transfers.length) {
      table.replaceChildren(h('p', { class: 'muted', 'data-testid': 'history-empty' }, 'No transfers match these filters.'));
    } else {
      // On the fleet a transfer is its robot's id and the robot's own transfer id.
      const onFleet = robots !== null;
      table.replaceChildren(h('table', { class: 'data', 'data-testid': 'history-table' },
        h('caption', { class: 'sr-only' }, 'Transfers, newest first'),
        h('thead', {}, h('tr', {}, ['Transfer', onFleet ? 'Robot' : null, 'Started', 'Patient', 'From → to', 'Outcome'].filter(Boolean).map((c) => h('th', { scope: 'col' }, c)))),
        h('tbody', {}, page.transfers.map((t) => {
          const pt = patients.get(t.patient_id);
          const key = onFleet ? `${t.robot}-${t.id}` : String(t.id);
          const href = onFleet ? `#/transfer/${t.id}?robot=${encodeURIComponent(t.robot)}` : `#/transfer/${t.id}`;
          return h('tr', { 'data-testid': `transfer-row-${key}` },
            h('th', { scope: 'row' }, h('a', { href, 'data-testid': `open-transfer-${key}` }, `Transfer ${t.id}`)),
            onFleet ? h('td', { class: 'robot-id', 'data-testid': 'transfer-robot' }, t.robot) : null,
            h('td', {}, when(t.started_at)),
            h('td', {}, pt ? pt.ward_code : `#${t.patient_id}`),
            h('td', {}, `${capital(t.from.kind)} ${fmt(t.from.seat_mm)} mm → ${t.to.kind} ${fmt(t.to.seat_mm)} mm`),
            h('td', {}, h('span', { class: `outcome outcome-${t.outcome}` }, words(OUTCOME_WORDS, t.outcome))));
        }))));
    }
    const first = page.total ? offset + 1 : 0;
    const last = Math.min(offset + page.transfers.length, page.total);
    const link = (label, to, enabled) => {
      const p = new URLSearchParams(params);
      p.set('offset', String(to));
      return enabled ? h('a', { class: 'btn', href: '#/history?' + p.toString() }, label) : h('span', { class: 'btn', 'aria-disabled': 'true' }, label);
    };
    pager.replaceChildren(
      link('Previous page', Math.max(0, offset - PAGE_SIZE), offset > 0),
      h('span', { class: 'pager-text' }, `${first}–${last} of ${page.total}`),
      link('Next page', offset + PAGE_SIZE, offset + PAGE_SIZE < page.total));
  })();
  return () => {};
}

// --- one transfer -----------------------------------------------------------------------------

export function transferScreen(app, main, id, params) {
  // On the fleet, transfer ids are each robot's own: the robot comes with the id.
  const robot = (params && params.get('robot')) || '';
  const body = h('div', {}, h('p', { class: 'muted' }, 'Loading…'));
  main.replaceChildren(h('h1', { tabindex: -1 }, robot ? `Transfer ${id} on ${robot}` : `Transfer ${id}`), body);
  (async () => {
    let t;
    try {
      t = await api('GET', `/api/v1/transfers/${id}` + query({ robot }));
    } catch (err) {
      body.replaceChildren(h('p', { class: 'error' }, err.message), h('a', { href: '#/history' }, 'Back to the history'));
      return;
    }
    const patients = await patientsById(app);
    const pt = patients.get(t.patient_id);
    const csvError = h('p', { class: 'form-error', role: 'alert' });
    const forces = h('div', { class: 'figure', 'data-testid': 'forces-plot' });
    const pressure = h('div', { class: 'figure', 'data-testid': 'pressure-plot' });
    const surveyBox = h('div', { 'data-testid': 'survey-answers' });
    if (t.survey) {
      surveyBox.append(h('table', { class: 'data survey-table' },
        h('caption', { class: 'sr-only' }, 'Survey answers'),
        h('tbody', {}, SURVEY_STAGES.map(([key, label]) => h('tr', {},
          h('th', { scope: 'row' }, label),
          h('td', {}, h('span', { class: `level level-${t.survey[key]}` }, capital(t.survey[key]))))))),
      t.survey.comment ? h('p', { class: 'comment' }, h('strong', {}, 'Comment: '), t.survey.comment) : null,
      h('p', { class: 'muted' }, `Submitted ${when(t.survey.submitted_at)}`));
    } else {
      surveyBox.append(h('p', { class: 'muted' }, 'No survey yet.'));
    }
    const phases = t.phases || [];
    // Robot time counts from the server's start; show times from the transfer's start.
    const origin = phases.length && typeof phases[0].robot_time_s === 'number' ? phases[0].robot_time_s
      : t.stages.length ? t.stages[0].start_s : 0;
    const since = (v) => (typeof v === 'number' ? v - origin : null);
    body.replaceChildren(
      h('section', { class: 'panel' },
        h('dl', { class: 'facts' },
          t.robot ? [h('dt', {}, 'Robot'), h('dd', { 'data-testid': 'transfer-robot' }, t.robot)] : null,
          h('dt', {}, 'Outcome'), h('dd', { 'data-testid': 'transfer-outcome' }, h('span', { class: `outcome outcome-${t.outcome}` }, words(OUTCOME_WORDS, t.outcome))),
          h('dt', {}, 'Patient'), h('dd', {}, pt ? `${pt.ward_code} · ${fmt(pt.height_mm)} mm · ${fmt(pt.weight_kg, 1)} kg` : `#${t.patient_id}`),
          h('dt', {}, 'From'), h('dd', {}, `${capital(t.from.kind)}, seat ${fmt(t.from.seat_mm)} mm`),
          h('dt', {}, 'To'), h('dd', {}, `${capital(t.to.kind)}, seat ${fmt(t.to.seat_mm)} mm`),
          h('dt', {}, 'Distance'), h('dd', {}, `${fmt(t.distance_m, 1)} m`),
          h('dt', {}, 'Planned motion'), h('dd', {}, `${fmt(t.planned_duration_s)} s`),
          h('dt', {}, 'Started'), h('dd', {}, when(t.started_at)),
          h('dt', {}, 'Ended'), h('dd', {}, when(t.ended_at))),
        app.can('GET', '/api/v1/transfers/{id}/telemetry.csv')
          ? h('div', { class: 'btn-row' }, h('button', { type: 'button', class: 'btn', 'data-testid': 'export-telemetry', onclick: async () => {
            csvError.textContent = '';
            try { await download(`/api/v1/transfers/${id}/telemetry.csv`, `transfer-${id}-telemetry.csv`); } catch (err) { csvError.textContent = err.message; }
          } }, 'Telemetry (CSV)'), csvError) : null),
      h('div', { class: 'detail-grid' },
        h('section', { class: 'panel', 'aria-labelledby': 'survey-h' }, h('h2', { id: 'survey-h' }, 'Comfort survey'), surveyBox),
        h('section', { class: 'panel', 'aria-labelledby': 'faults-h' }, h('h2', { id: 'faults-h' }, 'Faults'),
          t.faults.length ? h('ul', { class: 'faults', 'data-testid': 'faults' }, t.faults.map((f) => h('li', {},
            h('strong', {}, words(FAULT_WORDS, f.code) + (f.rod ? ` (rod ${f.rod})` : '')),
            ` ${fmt(since(f.robot_time_s), 1)} s after the start`, f.advice ? h('br') : null,
            // What the operator was told then, not an instruction now.
            f.advice ? h('span', { class: 'muted', 'data-testid': 'fault-advice' }, `The operator was told then: “${capital(f.advice)}”`) : null))) : h('p', { class: 'muted' }, 'None.'),
          h('details', {}, h('summary', {}, `Phases (${phases.length})`),
            h('ol', { class: 'phases' }, phases.map((p) => h('li', {}, `${words(PHASE_WORDS, p.phase)}: ${fmt(since(p.robot_time_s), 1)} s`)))))),
      app.can('GET', '/api/v1/transfers/{id}/forces.svg')
        ? h('section', { class: 'panel', 'aria-labelledby': 'forces-h' }, h('h2', { id: 'forces-h' }, 'Rod forces over time'), forces) : null,
      h('section', { class: 'panel', 'aria-labelledby': 'stages-h' }, h('h2', { id: 'stages-h' }, 'Stages'),
        t.stages.length ? h('table', { class: 'data', 'data-testid': 'stages' },
          h('thead', {}, h('tr', {}, ['Stage', 'Starts (s after the start)', 'Duration (s)', 'Largest rod force (N), rods 1–4', 'Body angle (°)'].map((c) => h('th', { scope: 'col' }, c)))),
          h('tbody', {}, t.stages.map((st) => h('tr', {},
            h('th', { scope: 'row' }, capital(words(PHASE_WORDS, st.stage))),
            h('td', {}, fmt(since(st.start_s), 1)),
            h('td', {}, fmt(st.end_s - st.start_s, 1)),
            h('td', {}, (st.max_force_n || []).map((f) => fmt(f)).join(' / ')),
            h('td', {}, `${fmt(st.body_angle_min_deg, 1)}–${fmt(st.body_angle_max_deg, 1)}`))))) : h('p', { class: 'muted' }, 'No stage summaries.')),
      h('section', { class: 'panel', 'aria-labelledby': 'pressure-h' }, h('h2', { id: 'pressure-h' }, 'Back pressure by stage'),
        app.can('GET', '/api/v1/transfers/{id}/pressure.svg') ? pressure : null,
        t.pressure.length ? h('table', { class: 'data' },
          h('thead', {}, h('tr', {}, ['Stage', 'Peak (kPa)', 'Minimum (kPa)', 'Largest variation (kPa)', 'Mean rate (kPa/s)'].map((c) => h('th', { scope: 'col' }, c)))),
          h('tbody', {}, t.pressure.map((p) => h('tr', {},
            h('th', { scope: 'row' }, capital(p.survey_stage)),
            h('td', {}, fmt(p.peak_kpa, 1)), h('td', {}, fmt(p.min_kpa, 1)),
            h('td', {}, fmt(p.max_variation_kpa, 1)), h('td', {}, fmt(p.mean_rate_kpa_s, 2)))))) : null));
    if (app.can('GET', '/api/v1/transfers/{id}/forces.svg')) inlineSvg(forces, `/api/v1/transfers/${id}/forces.svg`);
    if (app.can('GET', '/api/v1/transfers/{id}/pressure.svg')) inlineSvg(pressure, `/api/v1/transfers/${id}/pressure.svg`);
  })();
  return () => {};
}

// --- the comfort report -----------------------------------------------------------------------

export function reportScreen(app, main, params) {
  // The fleet renders no figures: its report is the table.
  const figure = app.can('GET', '/api/v1/reports/comfort.svg') ? h('div', { class: 'figure', 'data-testid': 'comfort-plot' }) : null;
  const table = h('div', { class: 'table-box' });
  const filtersSlot = h('div', {});
  const exportError = h('p', { class: 'form-error', role: 'alert' });
  const filter = apiFilter(params);
  main.replaceChildren(
    h('h1', { tabindex: -1 }, 'Comfort report'),
    filtersSlot,
    h('section', { class: 'panel' }, figure, table,
      app.can('GET', '/api/v1/surveys.csv') ? h('div', { class: 'btn-row' }, h('button', { type: 'button', class: 'btn', onclick: async () => {
        exportError.textContent = '';
        try { await download('/api/v1/surveys.csv' + query(filter), 'surveys.csv'); } catch (err) { exportError.textContent = err.message; }
      } }, 'Survey history (CSV)')) : null, exportError));
  (async () => {
    const [patients, robots] = await Promise.all([patientsById(app), robotIds(app)]);
    const form = filterForm(params, patients, (p) => app.go('#/report' + (p.toString() ? '?' + p.toString() : '')), { robots });
    filtersSlot.replaceChildren(form);
    clearErrors(form);
    try {
      const report = await api('GET', '/api/v1/reports/comfort' + query(filter));
      table.replaceChildren(h('table', { class: 'data', 'data-testid': 'comfort-table' },
        h('caption', {}, `${report.surveys} survey${report.surveys === 1 ? '' : 's'}`),
        h('thead', {}, h('tr', {}, ['Stage', ...LEVELS.map(capital), 'Good or comfortable'].map((c) => h('th', { scope: 'col' }, c)))),
        h('tbody', {}, report.stages.map((st) => h('tr', {},
          h('th', { scope: 'row' }, capital(st.stage)),
          LEVELS.map((l) => h('td', {}, String(st[l]))),
          h('td', {}, `${Math.round(st.good_or_comfortable_share * 100)} %`))))));
      if (figure) inlineSvg(figure, '/api/v1/reports/comfort.svg' + query(filter));
    } catch (err) {
      table.replaceChildren(h('p', { class: 'error' }, showError(form, err)));
    }
  })();
  return () => {};
}
