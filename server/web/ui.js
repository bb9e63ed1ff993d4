// Small building blocks the screens share: element creation (screens build only the controls a
// role may use, so nothing forbidden is ever in the page), the words a nurse reads for phases and
// faults, the alert area, form fields with their error text, and inlining server-rendered SVG.

import { text } from './api.js';

/** Creates an element: h('button', { class: 'x', onclick: f }, 'Label', child…). */
export function h(tag, attrs, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === false || v === null || v === undefined) continue;
    if (k.startsWith('on') && typeof v === 'function') el.addEventListener(k.slice(2), v);
    else if (k === 'dataset') Object.assign(el.dataset, v);
    else if (v === true) el.setAttribute(k, '');
    else el.setAttribute(k, String(v));
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

/** What each phase means, in a nurse's words. */
export const PHASE_WORDS = {
  idle: 'Ready',
  approach: 'Moving to the patient',
  awaiting_sling: 'Waiting: fit the sling',
  lift: 'Lifting',
  steady_transport: 'Carrying',
  lower: 'Lowering',
  paused: 'Paused',
  aborting: 'Aborting: going back',
  abort_hold: 'Aborted: holding the patient',
  held: 'Holding still',
  emergency_stopped: 'Emergency stop: robot held',
  recovering: 'Lowering slowly (recovery)',
  recovery_required: 'Recovery needed',
  completed: 'Transfer complete',
  aborted: 'Transfer aborted',
  recovered: 'Recovered: patient lowered',
};

/** The transfer stages, in order, as the stage strip shows them. */
export const STAGES = [
  ['approach', 'Approach'],
  ['awaiting_sling', 'Fit sling'],
  ['lift', 'Lift'],
  ['steady_transport', 'Carry'],
  ['lower', 'Lower'],
  ['completed', 'Done'],
];

/** What each fault code means, in a nurse's words (the server adds what to do). */
export const FAULT_WORDS = {
  rod_stall: 'A lifting rod stopped moving',
  overload: 'A lifting rod is carrying too much force',
  encoder_dropout: 'A rod position sensor stopped reporting',
  pressure_dropout: 'The back-pressure sensor stopped reporting',
  vision_lost: 'The camera lost sight of the patient',
  obstacle: 'Something is in the robot\'s way',
  emergency_stop: 'The emergency stop was pressed',
  limit_violation: 'A safety limit was reached',
};

export const OUTCOME_WORDS = {
  in_progress: 'In progress',
  completed: 'Completed',
  aborted: 'Aborted',
  held: 'Held',
  recovered: 'Recovered',
  interrupted: 'Interrupted',
  refused: 'Refused',
};

export const LEVELS = ['uncomfortable', 'acceptable', 'good', 'comfortable'];
export const SURVEY_STAGES = [
  ['starting', 'Starting (leaving the seat)'],
  ['lifting', 'Lifting'],
  ['steady', 'Steady (being carried)'],
  ['lowering', 'Lowering'],
  ['overall', 'Overall'],
];

export function words(table, key) {
  return table[key] || String(key || '').replace(/_/g, ' ');
}

export function capital(s) {
  return s ? s[0].toUpperCase() + s.slice(1) : s;
}

// --- alerts ----------------------------------------------------------------------------------

const alerts = new Map();

/**
 * Shows (or replaces) the alert `key` at once: { level: 'danger'|'warning'|'info', title, text,
 * next }. `next` says what to do. One alert per key, so a repeating condition never piles up.
 */
export function showAlert(key, { level = 'warning', title, text: body, next }) {
  const area = document.getElementById('alerts');
  if (!area) return;
  const sig = [level, title, body, next].join('|');
  const old = alerts.get(key);
  if (old && old.sig === sig) return;
  const el = h('div', { class: `alert alert-${level}`, 'data-testid': `alert-${key}`, role: level === 'danger' ? 'alert' : 'status' },
    h('p', { class: 'alert-title' }, title),
    body ? h('p', {}, body) : null,
    next ? h('p', { class: 'alert-next' }, h('strong', {}, 'What to do: '), next) : null);
  if (old) old.el.replaceWith(el); else area.append(el);
  alerts.set(key, { el, sig });
}

export function clearAlert(key) {
  const old = alerts.get(key);
  if (old) { old.el.remove(); alerts.delete(key); }
}

export function clearAllAlerts() {
  for (const key of [...alerts.keys()]) clearAlert(key);
}

// --- forms -----------------------------------------------------------------------------------

/**
 * A labelled input with a hint and an error slot: { id, label, hint, field, ...input attributes }.
 * `field` is the API field name, so a server error naming it lands here.
 */
export function field({ id, label, hint, field: apiField, tag = 'input', ...attrs }) {
  const hintId = hint ? id + '-hint' : null;
  const errId = id + '-error';
  const input = h(tag, { id, name: apiField || id, 'aria-describedby': [hintId, errId].filter(Boolean).join(' '), ...attrs });
  return h('div', { class: 'field', 'data-field': apiField || id },
    h('label', { for: id }, label),
    hint ? h('p', { class: 'hint', id: hintId }, hint) : null,
    input,
    h('p', { class: 'error', id: errId, 'aria-live': 'polite' }));
}

/** Shows an API error next to the field it names within `form`, or in the form's own slot. */
export function showError(form, err) {
  clearErrors(form);
  const name = err && err.field;
  let slot = name && form.querySelector(`[data-field="${CSS.escape(name)}"] .error`);
  if (!slot && name && name.includes('.')) {
    slot = form.querySelector(`[data-field="${CSS.escape(name.split('.')[0])}"] .error`);
  }
  if (!slot) slot = form.querySelector('.form-error');
  const message = err ? err.message : 'Something went wrong.';
  if (slot) {
    slot.textContent = message;
    const box = slot.closest('[data-field]');
    const input = box && box.querySelector('input, select, textarea');
    if (input) { input.setAttribute('aria-invalid', 'true'); input.focus(); }
  }
  return message;
}

export function clearErrors(form) {
  for (const e of form.querySelectorAll('.error, .form-error')) e.textContent = '';
  for (const i of form.querySelectorAll('[aria-invalid]')) i.removeAttribute('aria-invalid');
}

/** A number input's value, or null when empty. */
export function numberValue(input) {
  const v = input.value.trim();
  return v === '' ? null : Number(v);
}

// --- figures ---------------------------------------------------------------------------------

/**
 * Fetches a server-rendered SVG with the token and puts it into `box` (an <img> cannot send the
 * header). Only a parsed <svg> element is inserted: the text never becomes HTML.
 */
export async function inlineSvg(box, path) {
  box.replaceChildren(h('p', { class: 'muted' }, 'Loading the figure…'));
  try {
    const src = await text(path, 'image/svg+xml');
    const doc = new DOMParser().parseFromString(src, 'image/svg+xml');
    const svg = doc.documentElement;
    if (!svg || svg.nodeName !== 'svg' || doc.querySelector('parsererror')) throw new Error('not an SVG');
    for (const s of svg.querySelectorAll('script, foreignObject')) s.remove();
    svg.removeAttribute('width');
    svg.removeAttribute('height');
    svg.classList.add('figure-svg');
    box.replaceChildren(document.importNode(svg, true));
  } catch (err) {
    box.replaceChildren(h('p', { class: 'error' }, 'The figure could not be loaded: ' + (err.message || err)));
  }
}

/** Formats a number with `digits` decimals, or a dash when missing. */
export function fmt(v, digits = 0) {
  return typeof v === 'number' && Number.isFinite(v) ? v.toFixed(digits) : '–';
}

/** An RFC 3339 time as local date and time with its zone ("16 Dec 2026, 14:26:05 UTC"). */
export function when(iso) {
  if (!iso) return '–';
  const d = new Date(iso);
  return Number.isNaN(d.getTime()) ? iso : d.toLocaleString(undefined, {
    year: 'numeric', month: 'short', day: 'numeric', hour: '2-digit', minute: '2-digit', second: '2-digit', timeZoneName: 'short',
  });
}
