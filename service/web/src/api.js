// The page's only door to the service: every request goes through `request`, which adds the
// API key the user entered (none on a local server without keys) and turns problem documents
// (RFC 9457, with `errors: [{path, message}]`) into ApiError.

const KEY_STORAGE = "meshgen.apiKey";

export class ApiError extends Error {
  constructor(status, problem) {
    super(problem.detail || problem.title || `HTTP ${status}`);
    this.status = status;
    this.code = problem.code || "";
    this.errors = Array.isArray(problem.errors) ? problem.errors : [];
  }
}

export function apiKey() {
  try {
    return window.localStorage.getItem(KEY_STORAGE) || "";
  } catch {
    return "";
  }
}

export function setApiKey(key) {
  try {
    if (key) window.localStorage.setItem(KEY_STORAGE, key);
    else window.localStorage.removeItem(KEY_STORAGE);
  } catch {
    // storage disabled: the key lives for this page only
  }
  sessionKey = key;
}

let sessionKey = null;

function headers(extra) {
  const h = new Headers(extra || {});
  const key = sessionKey ?? apiKey();
  if (key) h.set("Authorization", `Bearer ${key}`);
  return h;
}

async function request(method, path, { body, type, raw } = {}) {
  const init = { method, headers: headers(type ? { "Content-Type": type } : {}) };
  if (body !== undefined) init.body = body;
  let resp;
  try {
    resp = await fetch(path, init);
  } catch (err) {
    throw new ApiError(0, { detail: `the service cannot be reached (${err.message})` });
  }
  if (!resp.ok) {
    let problem = {};
    try {
      problem = await resp.json();
    } catch {
      problem = { detail: `HTTP ${resp.status}` };
    }
    throw new ApiError(resp.status, problem);
  }
  if (raw) return resp;
  if (resp.status === 204) return null;
  return resp.json();
}

const enc = encodeURIComponent;

export const api = {
  validate: (text) => request("POST", "/v1/jobs:validate", { body: text, type: "application/json" }),
  submit: (text) => request("POST", "/v1/jobs", { body: text, type: "application/json" }),
  list: () => request("GET", "/v1/jobs?page_size=50"),
  job: (id) => request("GET", `/v1/jobs/${enc(id)}`),
  cancel: (id) => request("POST", `/v1/jobs/${enc(id)}:cancel`),
  report: (id) => request("GET", `/v1/jobs/${enc(id)}/report`),
  surface: (id) => request("GET", `/v1/jobs/${enc(id)}/surface`),
  volume: (id) => request("GET", `/v1/jobs/${enc(id)}/volume`),
  description: (id) => request("GET", `/v1/jobs/${enc(id)}/description`, { raw: true }),
  mesh: (id, fmt) => request("GET", `/v1/jobs/${enc(id)}/mesh?format=${enc(fmt)}`, { raw: true }),
  reportFile: (id) => request("GET", `/v1/jobs/${enc(id)}/report`, { raw: true }),
  upload: (file) => {
    const form = new FormData();
    form.append("file", file, file.name);
    return request("POST", "/v1/uploads", { body: form });
  },
};
