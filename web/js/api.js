// The public HTTP API (DESIGN section 7) and a durable outbox for answers.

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
 * Answers waiting for the server's acknowledgement, kept in localStorage so that
 * a reload, a closed tab or a dropped network loses none. They are sent in order,
 * each with its own response_id, until the server acknowledges (or refuses) it.
 */
export class Outbox {
  constructor(key) { this.key = key; }
  items() { return JSON.parse(localStorage.getItem(this.key) || "[]"); }
  save(items) { localStorage.setItem(this.key, JSON.stringify(items)); }
  add(item) { this.save([...this.items(), item]); }
  get size() { return this.items().length; }

  /** Send everything; retries network failures with backoff. Calls onAck(item, ack). */
  async flush(token, { onAck = () => {}, onRetry = () => {} } = {}) {
    let delay = 500;
    while (this.size > 0) {
      const item = this.items()[0];
      try {
        const ack = await request("POST", "/api/v1/participant/responses", { token, body: item });
        this.save(this.items().filter((x) => x.response_id !== item.response_id));
        onAck(item, ack);
        delay = 500;
      } catch (error) {
        if (error instanceof ApiError && error.status >= 400 && error.status < 500 && error.status !== 429) {
          // Refused (an expired task, say): the server stored nothing; drop it and go on.
          this.save(this.items().filter((x) => x.response_id !== item.response_id));
          onAck(item, null, error);
          continue;
        }
        onRetry(error);
        await sleep(delay);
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
