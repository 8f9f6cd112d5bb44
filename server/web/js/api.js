// The public HTTP API (the method, docs/method.md), per-participant storage and a durable outbox for answers.

export class ApiError extends Error {
  constructor(status, body) {
    super((body && body.message) || `HTTP ${status}`);
    this.status = status;
    this.body = body;
  }
}

export async function request(method, path, { token = null, body = undefined } = {}) {
  const headers = { Accept: "application/json" };
  if (token) headers.Authorization = `Bearer ${token}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const response = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const text = await response.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch { data = { message: text }; }
  if (!response.ok) throw new ApiError(response.status, data);
  return data;
}

export const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

/**
 * What to do with an answer the server did not acknowledge (README, "The outbox"):
 * - "reauth": 401, the token no longer works: join again with the same ids, re-send the same response_id;
 * - "retry": no answer at all (network), 5xx, 408, 425 or 429: the server may take it later;
 * - "drop": any other 4xx (400, 403, 404, 409, 410, 413, 422): the server refused this answer
 *   for a reason re-sending cannot fix (unknown or expired task, already answered, invalid).
 */
export function outcomeOf(error) {
  if (!(error instanceof ApiError)) return "retry";
  const s = error.status;
  if (s === 401) return "reauth";
  if (s === 408 || s === 425 || s === 429 || s >= 500) return "retry";
  if (s >= 400 && s < 500) return "drop";
  return "retry";
}

/**
 * localStorage for one participation: one study and one external id (PROLIFIC_PID), so a
 * shared browser never gives one person's token to another. Nothing here is ever cleared
 * wholesale; each participation only touches its own keys.
 */
export class ParticipantStore {
  constructor(slug, externalId) {
    this.prefix = `legibility:v2:${slug}:${externalId ? `pid=${externalId}` : "anonymous"}:`;
  }
  get(name) { return localStorage.getItem(this.prefix + name); }
  set(name, value) {
    if (value === null || value === undefined) localStorage.removeItem(this.prefix + name);
    else localStorage.setItem(this.prefix + name, value);
  }
  getJSON(name, fallback) { const v = this.get(name); return v === null ? fallback : JSON.parse(v); }
  setJSON(name, value) { this.set(name, JSON.stringify(value)); }
  get token() { return this.get("token"); }
  set token(value) { this.set("token", value); }
}

/**
 * Answers waiting for the server's acknowledgement, kept in localStorage so that a reload,
 * a closed tab or a dropped network loses none. They are sent in order, each with its own
 * response_id; an answer leaves the outbox only when the server stored it or refused it for
 * good (then it is kept in a "refused" log beside the outbox, with the server's reason).
 */
export class Outbox {
  constructor(store) { this.store = store; }
  items() { return this.store.getJSON("outbox", []); }
  save(items) { this.store.setJSON("outbox", items); }
  add(item) { this.save([...this.items(), item]); }
  get size() { return this.items().length; }
  remove(item) { this.save(this.items().filter((x) => x.response_id !== item.response_id)); }
  refused() { return this.store.getJSON("refused", []); }

  /**
   * Send everything. `auth` is {token(), reauth()}: reauth() joins again and resolves with
   * the new token, or throws an ApiError when the server will not resume this participation
   * (the outbox is then kept and the error thrown to the caller).
   */
  async flush(auth, { onAck = () => {}, onRetry = () => {}, onDrop = () => {} } = {}) {
    let delay = 500;
    let reauths = 0;
    while (this.size > 0) {
      const item = this.items()[0];
      try {
        const ack = await request("POST", "/api/v1/participant/responses", { token: auth.token(), body: item });
        this.remove(item);
        onAck(item, ack);
        delay = 500;
        reauths = 0;
        continue;
      } catch (error) {
        const outcome = outcomeOf(error);
        if (outcome === "drop") {
          this.remove(item);
          const log = [...this.refused(), { ...item, status: error.status, error: error.body && error.body.error }];
          this.store.setJSON("refused", log.slice(-50));
          onDrop(item, error);
          continue;
        }
        if (outcome === "reauth") {
          // Two devices on a server that rotates tokens take turns: back off after the first re-join.
          if (reauths++ > 0) { await sleep(delay); delay = Math.min(delay * 2, 8000); }
          try { await auth.reauth(); continue; } catch (again) {
            if (outcomeOf(again) !== "retry") throw again;
            error = again;
          }
        }
        onRetry(error);
        const hinted = error instanceof ApiError && error.status === 429 && error.body && error.body.retry_after;
        await sleep(hinted ? Math.min(1000 * hinted, 15000) : delay);
        delay = Math.min(delay * 2, 8000);
      }
    }
  }
}

export function newResponseId() {
  if (crypto.randomUUID) return crypto.randomUUID().replaceAll("-", "");
  const bytes = crypto.getRandomValues(new Uint8Array(16));
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}
