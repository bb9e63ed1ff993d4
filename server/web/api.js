// The web app's door to the REST API: every call carries the bearer token from sessionStorage
// (never a URL), and every refusal becomes an ApiError with the server's code, message and field,
// so a form can show the message next to the field it names.

const TOKEN_KEY = 'nursebot.token';
const LEASE_KEY = 'nursebot.lease';
const TRANSFER_KEY = 'nursebot.transfer';

/** A refused or failed call. `status` 0 means the server could not be reached. */
export class ApiError extends Error {
  constructor(status, code, message, field) {
    super(message);
    this.status = status;
    this.code = code;
    this.field = field || null;
  }
}

export const session = {
  get token() { return sessionStorage.getItem(TOKEN_KEY) || ''; },
  set token(v) { v ? sessionStorage.setItem(TOKEN_KEY, v) : sessionStorage.removeItem(TOKEN_KEY); },
  /** The control lease this page holds: { lease_id, holder } or null. */
  get lease() {
    try { return JSON.parse(sessionStorage.getItem(LEASE_KEY) || 'null'); } catch { return null; }
  },
  set lease(v) { v ? sessionStorage.setItem(LEASE_KEY, JSON.stringify(v)) : sessionStorage.removeItem(LEASE_KEY); },
  /** The transfer this page started: { id, from, to, chassis_start_m } or null. */
  get transfer() {
    try { return JSON.parse(sessionStorage.getItem(TRANSFER_KEY) || 'null'); } catch { return null; }
  },
  set transfer(v) { v ? sessionStorage.setItem(TRANSFER_KEY, JSON.stringify(v)) : sessionStorage.removeItem(TRANSFER_KEY); },
  clear() { sessionStorage.removeItem(TOKEN_KEY); sessionStorage.removeItem(LEASE_KEY); sessionStorage.removeItem(TRANSFER_KEY); },
};

/** Called when the server no longer accepts the token (set by the app). */
let onUnauthorized = () => {};
export function setUnauthorizedHandler(f) { onUnauthorized = f; }

function headers(extra) {
  const h = { Accept: 'application/json', ...extra };
  if (session.token) h.Authorization = 'Bearer ' + session.token;
  return h;
}

async function failure(res) {
  let body = null;
  try { body = await res.json(); } catch { /* not JSON */ }
  const e = body && body.error;
  if (res.status === 401) onUnauthorized();
  return new ApiError(res.status, e ? e.code : 'http_' + res.status,
    e ? e.message : `The server answered ${res.status}.`, e ? e.field : null);
}

/** Sends a request; resolves to the raw Response when it succeeded. */
export async function request(method, path, body, { timeoutMs = 15000, accept } = {}) {
  const init = { method, headers: headers(accept ? { Accept: accept } : {}), cache: 'no-store' };
  if (body !== undefined) {
    init.headers['Content-Type'] = 'application/json';
    init.body = JSON.stringify(body);
  }
  init.signal = AbortSignal.timeout(timeoutMs);
  let res;
  try {
    res = await fetch(path, init);
  } catch (err) {
    throw new ApiError(0, 'network', document.documentElement.dataset.site === 'fleet'
      ? 'The fleet server cannot be reached. Check this device\'s network connection.'
      : 'The robot\'s server cannot be reached. Check the tablet\'s network connection.');
  }
  if (!res.ok) throw await failure(res);
  return res;
}

/** A JSON call. */
export async function api(method, path, body, opts) {
  const res = await request(method, path, body, opts);
  if (res.status === 204) return null;
  return res.json();
}

/** A text resource (an SVG figure, a CSV). */
export async function text(path, accept) {
  const res = await request('GET', path, undefined, { accept });
  return res.text();
}

/** Downloads a CSV (or any file) the API serves, with the token in the header, as `name`. */
export async function download(path, name) {
  const res = await request('GET', path, undefined, { accept: 'text/csv', timeoutMs: 60000 });
  const blob = await res.blob();
  const url = URL.createObjectURL(blob);
  const a = document.createElement('a');
  a.href = url;
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

/** A query string from the non-empty entries of an object. */
export function query(params) {
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries(params)) if (v !== '' && v !== null && v !== undefined) q.set(k, v);
  const s = q.toString();
  return s ? '?' + s : '';
}
