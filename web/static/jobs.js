// The jobs list and the "start a job" form.
import {
  Api, ApiError, adminToken, answerLinks, askTokenForm, el, fmtRatio, fmtTime, tokenFromFragment,
} from "./api.js";
import { MapView, legend, useWorld } from "./map.js";
import { aboveTarget, phaseWords, verdict } from "./status.js";
import { FINISHED, JobStatus } from "./vocabulary.js";

const $ = (id) => document.getElementById(id);
let api = null;
let maps = [];
let chosen = null;   // the map the new job will use
let preview = null;
let timer = null;

async function main() {
  const fromLink = tokenFromFragment();
  if (fromLink) adminToken.set(fromLink);
  const token = adminToken.get();
  if (!token) { askToken(); return; }
  await begin(token);
}

function askToken(message) {
  $("jobs-card").hidden = true;
  $("new-card").hidden = true;
  $("sign-out").hidden = true;
  askTokenForm(message, async (t) => {
    adminToken.set(t);
    await begin(t);
  });
  $("auth-token").focus();
}

// The form starts from the service's own defaults (GET /api/params), so the browser, the API
// and the command line begin every job alike.
const FORM_PARAMS = {
  "p-demos": "demonstrations_per_word", "p-steps": "max_steps", "p-seed": "seed", "p-kappa": "kappa",
  "p-rollouts": "rollouts", "p-eval": "eval_every", "p-iters": "max_iterations",
  "p-people": "min_demonstrators",
};

async function loadDefaults() {
  const defaults = await api.get("/api/params");
  for (const [id, key] of Object.entries(FORM_PARAMS)) {
    if (defaults[key] != null) $(id).value = String(defaults[key]);
  }
}

async function begin(token) {
  api = new Api(token);
  try {
    await loadDefaults();
    await refresh();
  } catch (err) {
    if (err instanceof ApiError && (err.status === 401 || err.status === 403)) {
      adminToken.clear();
      askToken(`That token was not accepted (${err.message}).`);
      return;
    }
    throw err;
  }
  $("auth-card").hidden = true;
  $("jobs-card").hidden = false;
  $("new-card").hidden = false;
  $("sign-out").hidden = false;
  $("sign-out").onclick = () => { adminToken.clear(); clearInterval(timer); askToken(); };
  setupForm();
  $("jobs-status").onchange = () => { shown = PAGE; refresh().catch(() => {}); };
  $("jobs-more").onclick = () => { shown += PAGE; refresh().catch(() => {}); };
  clearInterval(timer);
  timer = setInterval(() => refresh().catch(() => {}), 3000);
}

// The list comes by pages (GET /api/jobs?status=&limit=&cursor=): the first `shown` jobs of the
// chosen status, newest first, read again every few seconds; "Older jobs" shows a page more.
const PAGE = 50;
let shown = PAGE;

async function refresh() {
  const query = new URLSearchParams({ limit: String(Math.min(shown, 500)) });
  const only = $("jobs-status").value;
  if (only) query.set("status", only);
  const page = await api.get(`/api/jobs?${query}`);
  const jobs = page.jobs;
  $("jobs-more").hidden = !page.next_cursor || shown >= 500;
  $("jobs-updated").textContent = `${jobs.length}${page.next_cursor ? "+" : ""} job${jobs.length === 1 ? "" : "s"} · updated ${new Date().toLocaleTimeString()}`;
  const key = JSON.stringify([only, ...jobs.map((j) => [j.id, j.status, j.phase, j.iteration, j.success_ratio, j.questions_asked, j.questions_answered, j.error])]);
  if (key === refresh.last) return;  // unchanged: keep the rows (and the keyboard focus in them)
  refresh.last = key;
  const body = $("jobs-body");
  body.textContent = "";
  for (const j of jobs) {
    const url = `/jobs/${encodeURIComponent(j.id)}`;
    body.append(el("tr", { dataset: { jobId: j.id } },
      el("td", {}, el("a", { href: url, class: "job-link" }, el("code", { text: j.id }))),
      el("td", { text: j.method }),
      el("td", { class: "status" }, statusCell(j)),
      el("td", { class: "phase", text: phaseWords(j.stage), title: j.phase }),
      el("td", { class: "num", text: String(j.iteration) }),
      el("td", { class: "num" }, ratioBar(j)),
      el("td", { class: "num", text: `${j.questions_asked} / ${j.questions_answered}` }),
      el("td", { class: "muted small", text: fmtTime(j.created_at.endsWith("Z") ? j.created_at : `${j.created_at}Z`) }),
    ));
  }
  $("jobs-empty").hidden = jobs.length > 0;
  $("jobs-empty").textContent = only ? `No ${only} jobs.` : "No jobs yet: start one.";
  $("jobs-table").hidden = jobs.length === 0;
}

/** The status badge, and for a failed job why it failed (the title has what to do next). */
function statusCell(j) {
  const v = verdict(j);
  const badge = el("span", { class: `badge status-${j.status}`, text: j.status, title: [v.text, v.next].filter(Boolean).join(" ") });
  if (j.status !== JobStatus.FAILED) return badge;
  const why = j.error || "no reason given";
  return el("span", {}, badge, el("span", { class: "why-failed", text: why.length > 110 ? `${why.slice(0, 107)}…` : why }));
}

/** The success ratio against the job's target: green above it, red for a finished job below. */
function ratioBar(j) {
  const x = j.success_ratio;
  const above = aboveTarget(j);
  const low = above === false && FINISHED.includes(j.status);
  const box = el("span", { class: `ratio${low ? " ratio-low" : above ? " ratio-ok" : ""}` });
  if (x != null) {
    const bar = el("span", { class: `ratio-bar${low ? " low" : ""}`, "aria-hidden": "true" });
    bar.style.setProperty("--v", String(Math.max(0, Math.min(1, x))));
    box.append(bar);
  }
  const kappa = j.params && j.params.kappa;
  box.append(el("span", { text: fmtRatio(x), title: kappa != null ? `target: above ${fmtRatio(kappa)}` : null }));
  return box;
}

// -- the new-job form ----------------------------------------------------------------------------
let formReady = false;

function setupForm() {
  if (formReady) return;
  formReady = true;
  for (const r of document.querySelectorAll('input[name="map-source"]')) {
    r.addEventListener("change", () => sourceChanged());
  }
  $("gen-btn").onclick = () => generate();
  $("map-select").onchange = () => {
    const m = maps.find((x) => x.id === $("map-select").value);
    if (m) showMap(m);
  };
  $("new-form").onsubmit = (ev) => { ev.preventDefault(); startJob(); };
  $("copy-btn").onclick = async () => {
    const input = $("created-url");
    try { await navigator.clipboard.writeText(input.value); $("copy-btn").textContent = "Copied"; }
    catch { input.select(); document.execCommand("copy"); $("copy-btn").textContent = "Copied"; }
    setTimeout(() => { $("copy-btn").textContent = "Copy"; }, 1500);
  };
}

async function sourceChanged() {
  const existing = document.querySelector('input[name="map-source"]:checked').value === "existing";
  $("gen-fields").hidden = existing;
  $("existing-fields").hidden = !existing;
  if (existing) {
    maps = await api.get("/api/maps");
    const sel = $("map-select");
    sel.textContent = "";
    if (!maps.length) sel.append(el("option", { value: "", text: "no maps yet" }));
    for (const m of maps.slice().reverse()) {
      sel.append(el("option", { value: m.id, text: `${m.id} · ${m.height}×${m.width}${m.seed != null ? ` · seed ${m.seed}` : ""}` }));
    }
    const m = maps.find((x) => x.id === sel.value);
    if (m) showMap(m);
  }
}

function formError(msg) {
  const e = $("new-error");
  e.hidden = !msg;
  e.textContent = msg || "";
}

async function generate() {
  formError(null);
  const spec = { height: Number($("gen-h").value), width: Number($("gen-w").value), seed: Number($("gen-seed").value) };
  $("gen-btn").disabled = true;
  $("preview-info").textContent = "Generating…";
  try {
    const m = await api.post("/api/maps", { generate: spec });
    showMap(m);
    return m;
  } catch (err) {
    formError(`Could not generate the map: ${err.message}`);
    $("preview-info").textContent = "No map.";
    return null;
  } finally {
    $("gen-btn").disabled = false;
  }
}

function showMap(m) {
  chosen = m;
  if (preview) preview.destroy();
  preview = new MapView($("preview"), m, { maxCell: 22, minCell: 2 });
  const look = useWorld(m.world);
  // the legend is the previewed map's world's
  const key = legend();
  key.id = "preview-legend";
  if ($("preview-legend")) $("preview-legend").replaceWith(key); else $("preview-wrap").after(key);
  const counts = look.regions.map(() => 0);
  for (const row of m.labels) for (const k of row) if (k != null) counts[k]++;
  const walls = m.grid.flat().filter((o) => look.objects[o].blocks).length;
  $("preview").setAttribute("aria-label", `Preview of map ${m.id}, ${m.height} by ${m.width}`);
  $("preview-info").textContent = `Map ${m.id}: ${m.height}×${m.width}${m.seed != null ? `, seed ${m.seed}` : ""}; ` +
    `region cells ${look.regions.map((r) => `${r.key} ${r.name} ${counts[r.k]}`).join(", ")}` +
    `${walls ? `; ${walls} wall cells` : ""}; ${look.moves.length} moves.`;
}

async function startJob() {
  formError(null);
  let m = chosen;
  const existing = document.querySelector('input[name="map-source"]:checked').value === "existing";
  if (existing) m = maps.find((x) => x.id === $("map-select").value) || null;
  else if (!m || m.height !== Number($("gen-h").value) || m.width !== Number($("gen-w").value) ||
           m.seed !== Number($("gen-seed").value)) m = await generate();
  if (!m) { formError(formErrorText()); return; }
  const num = (id) => Number($(id).value);
  const params = {};
  for (const [id, key] of Object.entries(FORM_PARAMS)) params[key] = num(id);
  $("start-btn").disabled = true;
  try {
    const body = { map_id: m.id, method: $("method").value, params };
    const words = $("instructions").value.trim();
    if (words) body.instructions = words;
    const job = await api.post("/api/jobs", body);
    answerLinks.set(job.id, job.answer_url);
    $("created").hidden = false;
    $("created-url").value = job.answer_url;
    $("created-open").href = job.answer_url;
    $("created-watch").href = `/jobs/${encodeURIComponent(job.id)}`;
    $("created-watch").textContent = `Watch job ${job.id} →`;
    await refresh();
    $("created-url").focus();
    $("created-url").select();
  } catch (err) {
    formError(`Could not start the job: ${err.message}`);
  } finally {
    $("start-btn").disabled = false;
  }
}

function formErrorText() { return "Choose or generate a map first."; }

main();
