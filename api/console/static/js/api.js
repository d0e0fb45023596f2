// The console's only way to the service: same-origin /api/v1 calls with the officer's bearer token.
// The token lives in sessionStorage, so it is gone when the tab closes and never reaches a cookie.

const TOKEN_KEY = "uavc.token";

export function token() {
  return sessionStorage.getItem(TOKEN_KEY);
}

export function setToken(value) {
  if (value) sessionStorage.setItem(TOKEN_KEY, value);
  else sessionStorage.removeItem(TOKEN_KEY);
}

export class ApiError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
  }
}

// fetch /api/v1<path>; JSON in and out. A 4xx/5xx becomes an ApiError carrying the API's "detail",
// which the forms show next to themselves.
export async function api(path, { method = "GET", body, raw = false } = {}) {
  const headers = { Authorization: `Bearer ${token()}` };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let response;
  try {
    response = await fetch(`/api/v1${path}`, {
      method, headers, body: body === undefined ? undefined : JSON.stringify(body),
    });
  } catch (err) {
    throw new ApiError(0, `the service cannot be reached (${err.message})`);
  }
  if (!response.ok) {
    let detail = `${response.status} ${response.statusText}`;
    try {
      const doc = await response.json();
      if (doc && doc.detail) detail = String(doc.detail);
    } catch { /* not JSON: keep the status line */ }
    throw new ApiError(response.status, detail);
  }
  if (raw) return response;
  return response.json();
}

// An authenticated image (a PNG result) as an object URL for an <img>.
export async function imageUrl(path) {
  const response = await api(path, { raw: true });
  return URL.createObjectURL(await response.blob());
}

export function telemetryUrl(rateHz) {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  return `${scheme}://${location.host}/api/v1/telemetry?token=${encodeURIComponent(token())}&rate_hz=${rateHz}`;
}
