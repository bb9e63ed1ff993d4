// The fleet page (on `nursebot fleet serve` only): every robot the fleet knows, with its last
// contact (the last push of records the fleet accepted, and how long ago by the fleet's clock),
// its phase and what it had waiting to send at that push, and its latest transfer. It reads
// GET /api/v1/fleet/overview again every half minute while it is open. Nothing here commands a
// robot.

import { api } from './api.js';
import { h, words, capital, when, PHASE_WORDS, OUTCOME_WORDS } from './ui.js';

/** How often the page reads the overview again, ms (a staff screen, not a live view). */
const REFRESH_MS = 30000;

/** How long ago, in words: "42 s ago", "5 min ago", "3 h ago", "2 days ago". */
function ago(seconds) {
  if (typeof seconds !== 'number' || !Number.isFinite(seconds)) return '';
  const s = Math.max(0, seconds);
  if (s < 60) return `${Math.round(s)} s ago`;
  if (s < 3600) return `${Math.floor(s / 60)} min ago`;
  if (s < 2 * 86400) return `${Math.floor(s / 3600)} h ago`;
  return `${Math.floor(s / 86400)} days ago`;
}

/** What a robot had waiting to send at its last push. */
function backlogText(b) {
  if (!b) return '–';
  if (b.records + b.telemetry + b.maps === 0) return 'Nothing';
  return `${b.records} records, ${b.telemetry} telemetry rows, ${b.maps} pressure maps`;
}

function robotRow(r) {
  const id = r.robot_id;
  const onRobot = `robot=${encodeURIComponent(id)}`;
  const latest = r.latest_transfer;
  return h('tr', { 'data-testid': `robot-row-${id}` },
    h('th', { scope: 'row' }, h('a', { href: `#/history?${onRobot}`, class: 'robot-id', 'data-testid': `robot-history-${id}`, title: `${id}'s transfers` }, id)),
    h('td', { 'data-testid': `robot-contact-${id}` }, r.last_contact_at
      ? [when(r.last_contact_at), h('br'), h('span', { class: 'muted' }, ago(r.since_contact_s))]
      : 'Never'),
    h('td', { 'data-testid': `robot-phase-${id}` }, r.phase
      ? capital(words(PHASE_WORDS, r.phase)) + (r.current_transfer ? ` (transfer ${r.current_transfer})` : '')
      : '–'),
    h('td', {}, backlogText(r.backlog_at_last_push)),
    h('td', {}, String(r.transfers)),
    h('td', { 'data-testid': `robot-latest-${id}` }, latest
      ? [h('a', { href: `#/transfer/${latest.id}?${onRobot}` }, `Transfer ${latest.id}`), ' ',
        h('span', { class: `outcome outcome-${latest.outcome}` }, words(OUTCOME_WORDS, latest.outcome)),
        h('br'), h('span', { class: 'muted' }, when(latest.started_at))]
      : 'None'));
}

export function fleetScreen(app, main) {
  const table = h('div', { class: 'table-box', 'aria-live': 'polite' }, h('p', { class: 'muted' }, 'Loading…'));
  const stamp = h('p', { class: 'muted', 'data-testid': 'robots-read-at' });
  main.replaceChildren(
    h('h1', { tabindex: -1 }, 'Robots'),
    h('p', { class: 'hint' }, 'Last contact is the last push of records the fleet accepted. A robot sends when it has records waiting, so one that is caught up and not in use stays quiet. What it had waiting is counted before that push was sent, so it includes what that push carried.'),
    table, stamp);
  let stopped = false;
  const load = async () => {
    let page;
    try {
      page = await api('GET', '/api/v1/fleet/overview');
    } catch (err) {
      if (!stopped) table.replaceChildren(h('p', { class: 'error' }, err.message));
      return;
    }
    if (stopped) return;
    if (!page.robots.length) {
      table.replaceChildren(h('p', { class: 'muted', 'data-testid': 'robots-empty' },
        'No robot is registered yet: each robot gets a token with “nursebot fleet token create --role robot --robot ID”.'));
    } else {
      table.replaceChildren(h('table', { class: 'data', 'data-testid': 'robots-table' },
        h('caption', { class: 'sr-only' }, 'Robots, by id'),
        h('thead', {}, h('tr', {}, ['Robot', 'Last contact', 'Phase then', 'Waiting before that push', 'Transfers', 'Latest transfer'].map((c) => h('th', { scope: 'col' }, c)))),
        h('tbody', {}, page.robots.map(robotRow))));
    }
    stamp.textContent = `Read ${when(new Date().toISOString())}; read again every ${REFRESH_MS / 1000} s.`;
  };
  load();
  const timer = setInterval(load, REFRESH_MS);
  return () => { stopped = true; clearInterval(timer); };
}
