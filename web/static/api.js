// fetch with the bearer header, token storage, and a Server-Sent Events reader over fetch()
// (EventSource can't send an Authorization header; this keeps the token out of URLs and logs).

/** An error answer: its status, its `detail` and, for a refusal a page acts on, its `code` (a `Reason`). */
export class ApiError extends Error {
  constructor(status, detail, code = null) {
    super(describeDetail(detail) || `HTTP ${status}`);
    this.status = status;
    this.detail = detail;
    this.code = code;
  }
}

/** A readable sentence from a FastAPI error detail (string, object or pydantic error list). */
export function describeDetail(detail) {
  if (detail == null) return "";
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {
    return detail.map((e) => {
      const loc = Array.isArray(e.loc) ? e.loc.filter((x) => x !== "body").join(".") : "";
      return loc ? `${loc}: ${e.msg}` : (e.msg || JSON.stringify(e));
    }).join("; ");
  }
  if (typeof detail === "object") return detail.message || JSON.stringify(detail);
  return String(detail);
}

/** The token from the page's fragment (#token=T), removed from the address bar afterwards. */
export function tokenFromFragment() {
  const params = new URLSearchParams(location.hash.replace(/^#/, ""));
  const token = params.get("token");
  if (token) {
    params.delete("token");
    const rest = params.toString();
    history.replaceState(null, "", location.pathname + location.search + (rest ? `#${rest}` : ""));
  }
  return token;
}

const ADMIN_KEY = "atig.adminToken";
export const adminToken = {
  get: () => sessionStorage.getItem(ADMIN_KEY),
  set: (t) => sessionStorage.setItem(ADMIN_KEY, t),
  clear: () => sessionStorage.removeItem(ADMIN_KEY),
};

/**
 * Show the page's token form (#auth-card, #auth-error, #auth-form, #auth-token) with an
 * optional error message; a non-empty token typed into it goes to onToken.
 */
export function askTokenForm(message, onToken) {
  const byId = (id) => document.getElementById(id);
  byId("auth-card").hidden = false;
  const err = byId("auth-error");
  err.hidden = !message;
  err.textContent = message || "";
  byId("auth-form").onsubmit = async (ev) => {
    ev.preventDefault();
    const t = byId("auth-token").value.trim();
    if (t) await onToken(t);
  };
}

const LINKS_KEY = "atig.answerUrls";
export const answerLinks = {
  all() {
    try { return JSON.parse(sessionStorage.getItem(LINKS_KEY) || "{}"); } catch { return {}; }
  },
  get(jobId) { return this.all()[jobId] || null; },
  set(jobId, url) {
    const all = this.all();
    all[jobId] = url;
    sessionStorage.setItem(LINKS_KEY, JSON.stringify(all));
  },
};

export function answerUrlFor(jobId, demonstratorToken) {
  return `${location.origin}/answer/${encodeURIComponent(jobId)}#token=${encodeURIComponent(demonstratorToken)}`;
}

export class Api {
  constructor(token) { this.token = token; }

  headers(extra = {}) {
    return { Authorization: `Bearer ${this.token}`, ...extra };
  }

  async raw(method, path, { body, query, signal, accept } = {}) {
    let url = path;
    if (query) {
      const q = new URLSearchParams();
      for (const [k, v] of Object.entries(query)) if (v != null) q.set(k, String(v));
      url += `?${q}`;
    }
    const init = { method, headers: this.headers(accept ? { Accept: accept } : {}), signal };
    if (body !== undefined) {
      init.headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(body);
    }
    return fetch(url, init);
  }

  async request(method, path, opts = {}) {
    const r = await this.raw(method, path, opts);
    if (r.status === 204) return null;
    const text = await r.text();
    let data = null;
    if (text) {
      try { data = JSON.parse(text); } catch { data = text; }
    }
    if (!r.ok) {
      throw data && typeof data === "object" ? new ApiError(r.status, data.detail, data.code || null)
        : new ApiError(r.status, data);
    }
    return data;
  }

  get(path, opts) { return this.request("GET", path, opts); }
  post(path, body, opts = {}) { return this.request("POST", path, { ...opts, body }); }

  async text(path, opts = {}) {
    const r = await this.raw("GET", path, opts);
    if (!r.ok) {
      let detail = null;
      try { detail = (await r.json()).detail; } catch { /* not JSON */ }
      throw new ApiError(r.status, detail);
    }
    return r.text();
  }

  /**
   * Read a job's event stream; calls onEvent({id, event, data}) for each event. Reconnects with
   * Last-Event-ID after a dropped connection; a 429 (the token holds its quota of streams: other
   * tabs) or a 503 is tried again too, with a longer, jittered backoff (state "busy") until a
   * slot frees; resolves when the server ends the stream (the job finished) or the signal aborts.
   */
  async events(jobId, onEvent, { after = 0, signal, onState } = {}) {
    let last = after;
    let delay = 500;
    while (!signal?.aborted) {
      try {
        const headers = this.headers({ Accept: "text/event-stream" });
        if (last) headers["Last-Event-ID"] = String(last);
        const r = await fetch(`/api/jobs/${encodeURIComponent(jobId)}/events`, { headers, signal });
        if (!r.ok) {
          let detail = null;
          try { detail = (await r.json()).detail; } catch { /* not JSON */ }
          const refused = new ApiError(r.status, detail);
          refused.retryAfter = Number(r.headers.get("Retry-After")) || 0;
          throw refused;
        }
        onState?.("live");
        delay = 500;
        const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
        let buffer = "";
        let ev = { id: null, event: "message", data: [] };
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buffer += value;
          let nl;
          while ((nl = buffer.search(/\r\n|\r|\n/)) >= 0) {
            const line = buffer.slice(0, nl);
            buffer = buffer.slice(nl + (buffer.startsWith("\r\n", nl) ? 2 : 1));
            if (line === "") {
              if (ev.data.length) {
                if (ev.id != null) last = Number(ev.id);
                const text = ev.data.join("\n");
                let data = text;
                try { data = JSON.parse(text); } catch { /* plain text */ }
                onEvent({ id: ev.id == null ? null : Number(ev.id), event: ev.event, data });
              }
              ev = { id: null, event: "message", data: [] };
            } else if (line.startsWith(":")) {
              // comment / keep-alive ping
            } else {
              const i = line.indexOf(":");
              const field = i < 0 ? line : line.slice(0, i);
              let val = i < 0 ? "" : line.slice(i + 1);
              if (val.startsWith(" ")) val = val.slice(1);
              if (field === "id") ev.id = val;
              else if (field === "event") ev.event = val;
              else if (field === "data") ev.data.push(val);
            }
          }
        }
        onState?.("ended");
        return last; // the server closes the stream once the job has finished
      } catch (err) {
        if (signal?.aborted) return last;
        const busy = err instanceof ApiError && (err.status === 429 || err.status === 503);
        if (!busy && err instanceof ApiError && err.status >= 400 && err.status < 500) {
          onState?.("error", err);
          throw err;
        }
        onState?.(busy ? "busy" : "reconnecting", err);
        const pause = busy ? Math.max(delay, 2000, 1000 * err.retryAfter) * (0.75 + Math.random() / 2)
          : delay;
        await new Promise((res) => setTimeout(res, pause));
        delay = Math.min(delay * 2, busy ? 30000 : 8000);
      }
    }
    return last;
  }
}

/**
 * A stable name for this browser's demonstrator of a job, so that the lease endpoint hands
 * back its own lease: kept in localStorage, so a closed tab reopened from the same link (or a
 * reload) is the same demonstrator and takes its question back at once.
 */
export function demonstratorName(jobId = "") {
  const key = `atig.demonstrator.${jobId}`;
  let store = sessionStorage;
  try { localStorage.getItem(key); store = localStorage; } catch { /* storage blocked */ }
  let name = store.getItem(key);
  if (!name) {
    const bytes = new Uint8Array(6);
    crypto.getRandomValues(bytes);
    name = "browser-" + Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
    store.setItem(key, name);
  }
  return name;
}

export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v == null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("on") && typeof v === "function") node.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(node.dataset, v);
    else node.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c == null || c === false) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

export function fmtRatio(x) {
  return x == null ? "—" : `${(100 * x).toFixed(0)} %`;
}

export function fmtTime(iso) {
  if (!iso) return "";
  const d = new Date(iso);
  return isNaN(d) ? iso : d.toLocaleString();
}

/** An SVG document from the server as an element safe to inline: no scripts, no event
 * handlers, no external references (null if it is not an SVG). */
export function safeSvg(text) {
  const svg = new DOMParser().parseFromString(text, "image/svg+xml").documentElement;
  if (svg.nodeName !== "svg") return null;
  svg.querySelectorAll("script, foreignObject").forEach((n) => n.remove());
  for (const n of [svg, ...svg.querySelectorAll("*")]) {
    for (const a of [...n.attributes]) {
      if (/^on/i.test(a.name) || (/href$/i.test(a.name) && !a.value.startsWith("#"))) n.removeAttribute(a.name);
    }
  }
  return svg;
}

/**
 * Size a drawing of the server's (in `box`, an overflow: auto box) to the box's width, but never
 * with its labels under 12 px on screen: a bigger drawing scrolls instead. Its on-screen scale
 * goes to `box.dataset.scale`.
 */
export function fitDrawing(box) {
  const svg = box.querySelector("svg");
  if (!svg) return;
  const vb = (svg.getAttribute("viewBox") || "").trim().split(/[\s,]+/).map(Number);
  if (vb.length !== 4 || !(vb[2] > 0)) return;
  const font = Number(svg.dataset.font) || 14;
  const avail = Math.max(120, box.clientWidth - 12);
  const width = Math.min(Math.max(avail, vb[2] * (12 / font)), vb[2] * 1.4);
  svg.style.width = `${Math.round(width)}px`;
  box.dataset.scale = (width / vb[2]).toFixed(3);
}
