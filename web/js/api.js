// Speaks the REST API (server/api/*.py) with the experimenter token. Errors keep what the
// server said: a 422's `detail` is a list of {field, value, message}, shown at each field.

/** An HTTP error from the API, with the server's explanation. */
export class ApiError extends Error {
  /**
   * @param {number} status
   * @param {string|{field: string, value: any, message: string}[]} detail
   * @param {string} what  the request, e.g. "POST /api/trials"
   */
  constructor(status, detail, what) {
    const text = Array.isArray(detail)
      ? detail.map((p) => `${p.field}: ${p.message}`).join("; ")
      : String(detail);
    super(`${what}: ${status}: ${text}`);
    this.status = status;
    this.detail = detail;
    this.problems = Array.isArray(detail) ? detail : [];
    this.text = text;
  }
}

/** The REST API of this page's server. */
export class Api {
  /** @param {string} token  the experimenter token */
  constructor(token) {
    this.token = token;
  }

  /**
   * One request; resolves to the parsed JSON body (or the Response for `raw`).
   * @param {string} method
   * @param {string} path  under the server, e.g. "/api/trials"
   * @param {{json?: any, text?: string, type?: string, raw?: boolean}} [body]
   */
  async request(method, path, body = {}) {
    const headers = { Authorization: `Bearer ${this.token}` };
    let payload;
    if (body.json !== undefined) {
      headers["Content-Type"] = "application/json";
      payload = JSON.stringify(body.json);
    } else if (body.text !== undefined) {
      headers["Content-Type"] = body.type ?? "text/plain";
      payload = body.text;
    }
    let res;
    try {
      res = await fetch(path, { method, headers, body: payload });
    } catch (err) {
      throw new ApiError(0, `the server did not answer (${err.message})`, `${method} ${path}`);
    }
    if (!res.ok) {
      let detail = res.statusText;
      try {
        detail = (await res.json()).detail ?? detail;
      } catch {
        detail = `${res.statusText} (no JSON body)`;
      }
      throw new ApiError(res.status, detail, `${method} ${path}`);
    }
    if (body.raw) return res;
    if (res.status === 204) return null;
    return res.json();
  }

  get(path) {
    return this.request("GET", path);
  }

  post(path, json) {
    return this.request("POST", path, json === undefined ? {} : { json });
  }

  put(path, json) {
    return this.request("PUT", path, { json });
  }

  /**
   * A binary resource (a PNG, a CSV) as a Blob.
   * @param {string} path
   * @returns {Promise<Blob>}
   */
  async blob(path) {
    const res = await this.request("GET", path, { raw: true });
    return res.blob();
  }

  /**
   * Download a resource as a file named `filename` (the token goes in the header, so a
   * plain link cannot do it).
   * @param {string} path
   * @param {string} filename
   */
  async download(path, filename) {
    const url = URL.createObjectURL(await this.blob(path));
    const a = document.createElement("a");
    a.href = url;
    a.download = filename;
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 10_000);
  }
}
