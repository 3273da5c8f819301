// Calls to the service's JSON API. Every failure becomes an ApiError whose message is a
// sentence an operator can read; the page never shows a raw error body.

const KEY_STORE = "tbm-api-key";

export class ApiError extends Error {
  constructor(message, status) {
    super(message);
    this.name = "ApiError";
    this.status = status;
  }
}

// The key lives in sessionStorage only: it is gone when the tab closes and never lands in
// localStorage, cookies or the page's URL.
export function storedKey() {
  try {
    return sessionStorage.getItem(KEY_STORE) || "";
  } catch {
    return "";
  }
}

export function storeKey(key) {
  try {
    if (key) sessionStorage.setItem(KEY_STORE, key);
    else sessionStorage.removeItem(KEY_STORE);
  } catch {
    // Private modes may refuse storage; the key then lasts for this one request.
  }
}

const FIELD_WORDS = {
  cutter_life: "cutter life",
  blocky_broken: "blocky-broken cutters",
  replace: "replaced cutters",
  move: "moves",
  performed: "your plan",
  recommendation_id: "recommendation",
  tbm_id: "TBM id",
};

function fieldWords(loc) {
  const parts = (loc || []).filter((p) => !["body", "query", "path", "header"].includes(p));
  if (!parts.length) return "";
  const [head, ...rest] = parts;
  const name = FIELD_WORDS[head] || String(head).replaceAll("_", " ");
  const position = rest.filter((p) => typeof p === "number");
  if (head === "cutter_life" && position.length) return `cutter ${position[0]}'s life`;
  return rest.length ? `${name} (${rest.join(" ")})` : name;
}

export function describeError(status, body) {
  if (body && Array.isArray(body.detail)) {
    const lines = body.detail.map((d) => {
      const where = fieldWords(d.loc);
      return where ? `${where}: ${d.msg}` : d.msg;
    });
    return `The service refused the request - ${lines.join("; ")}.`;
  }
  const detail = body && typeof body.detail === "string" ? body.detail : "";
  switch (status) {
    case 401:
      return "The API key is missing or wrong; enter the key the site administrator gave you.";
    case 404:
      return detail ? `Not found: ${detail}.` : "Not found.";
    case 503:
      return detail ? `The service is not ready: ${detail}.` : "The service is not ready.";
    default:
      if (status >= 500) return `The service failed (HTTP ${status}); try again or tell the site administrator.`;
      return detail ? `The service refused the request: ${detail}.` : `The service answered HTTP ${status}.`;
  }
}

export async function request(method, path, body, { withKey = false, key } = {}) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const apiKey = key ?? (withKey ? storedKey() : "");
  if (apiKey) headers["X-API-Key"] = apiKey;
  let response;
  try {
    response = await fetch(path, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
    });
  } catch (err) {
    throw new ApiError(`Cannot reach the service (${err.message}); check the network.`, 0);
  }
  let data = null;
  const text = await response.text();
  if (text) {
    try {
      data = JSON.parse(text);
    } catch {
      data = null;
    }
  }
  if (!response.ok) throw new ApiError(describeError(response.status, data), response.status);
  if (data === null) throw new ApiError("The service sent an answer this page cannot read.", response.status);
  return data;
}
