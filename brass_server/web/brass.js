// The pages' Brass client: it calls services exactly as any HTTP client would (JSON), and
// builds each service's methods from the service's own description. An API key, if the
// gateway needs one, is kept in sessionStorage and sent to this origin only.

const KEY = "brass-api-key";

export class BrassError extends Error {
  constructor(status, error) {
    super(error.message || `HTTP ${status}`);
    this.status = status;
    this.type = error.type || "Error";
    this.field = error.field;
    this.details = error;
  }
  toString() {
    return `${this.type}${this.field ? ` (${this.field})` : ""}: ${this.message}`;
  }
}

export function apiKey() {
  return sessionStorage.getItem(KEY) || "";
}

export function setApiKey(key) {
  if (key) sessionStorage.setItem(KEY, key);
  else sessionStorage.removeItem(KEY);
}

export async function request(method, path, body, { signal } = {}) {
  if (!path.startsWith("/")) throw new Error("same-origin paths only");
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (apiKey()) headers.Authorization = `Bearer ${apiKey()}`;
  const response = await fetch(path, {
    method,
    headers,
    body: body === undefined ? undefined : JSON.stringify(body),
    signal,
    credentials: "omit",
  });
  const text = await response.text();
  let answer = {};
  try {
    answer = text ? JSON.parse(text) : {};
  } catch {
    answer = { error: { type: "BadAnswer", message: text.slice(0, 200) } };
  }
  if (!response.ok) throw new BrassError(response.status, answer.error || {});
  return answer;
}

function query(bindings, extra = {}) {
  const q = new URLSearchParams({ ...bindings, ...extra }).toString();
  return q ? `?${q}` : "";
}

// A proxy of a service: one async function per method in its description.
export async function connect(service, bindings = {}) {
  const description = await request("GET", `/services/${service}`);
  const proxy = { description, bindings };
  for (const [name, method] of Object.entries(description.methods)) {
    const path = `/services/${description.name}@${description.version}/${name}`;
    proxy[name] = (inputs = {}, options = {}) =>
      request("POST", path + query(bindings, options.query || {}), inputs, options);
    proxy[name].submit = async (inputs = {}) => {
      const answer = await request("POST", path + query(bindings, { async: "1" }), inputs);
      return new Call(answer.call_id);
    };
    proxy[name].inputs = method.inputs;
    proxy[name].doc = method.doc;
  }
  return proxy;
}

// An asynchronous call: progress by long polls, a cancel that cancels the remote call.
export class Call {
  constructor(callId) {
    this.callId = callId;
    this.cancelled = false;
  }
  async result(onProgress = () => {}) {
    for (;;) {
      const state = await request("GET", `/calls/${this.callId}?wait_s=1`);
      onProgress(state.progress || 0, state.status);
      if (state.status === "done") return state.outputs;
      if (state.status === "failed" || state.status === "cancelled") {
        throw new BrassError(state.error?.status || 500, state.error || { message: state.status });
      }
    }
  }
  async cancel() {
    this.cancelled = true;
    return request("DELETE", `/calls/${this.callId}`);
  }
}

// Show an error (a BrassError's structured message, or any other) in an element.
export function showError(element, error) {
  element.textContent = error instanceof BrassError ? error.toString() : String(error);
  element.hidden = false;
  element.dataset.field = error?.field || "";
}

export function clearError(element) {
  element.textContent = "";
  element.hidden = true;
  element.dataset.field = "";
}

// The key field of every page (kept in sessionStorage, never sent elsewhere).
export function keyField(input) {
  input.value = apiKey();
  input.addEventListener("change", () => setApiKey(input.value.trim()));
}
