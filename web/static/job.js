// One job, live: progress over Server-Sent Events, the success-ratio curve, the hypothesis DFA,
// demonstrations replayed on the map, and the demonstrator link.
import {
  Api, ApiError, adminToken, answerLinks, answerUrlFor, askTokenForm, el, fmtRatio,
  fitDrawing, safeSvg, tokenFromFragment,
} from "./api.js";
import { MapView, legend, replay, shownWorld, symbolOf, useWorld, wordChips } from "./map.js";
import { aboveTarget, effortWords, phaseWords, verdict } from "./status.js";
import { EventKind, FINISHED, JobStatus, QueryKind } from "./vocabulary.js";

const $ = (id) => document.getElementById(id);
const jobId = decodeURIComponent(location.pathname.replace(/\/+$/, "").split("/").pop());
const tokenKey = `atig.token.${jobId}`;
const SERIES = ["#3b5bdb", "#c2255c", "#2b8a3e", "#e8590c", "#5f3dc4", "#0b7285", "#862e9c", "#5c940d"];

let api = null;
let token = null;
let job = null;
let map = null;
let demoView = null;
let demos = [];
let hypotheses = [];
let pinned = null;                 // an iteration the user picked (else: follow the newest)
let shownIteration = null;
const curves = new Map();          // iteration -> Map(step -> ratio)
const states = new Map();          // iteration -> number of DFA states
let refreshTimer = null;
let animTimer = null;
// questions over the job, from its events in order: one point per question put or answered
const timeline = [];               // [{asked, answered}]
const hypMarks = [];               // [{at, iteration}]
let askedN = 0;
let answeredN = 0;
let dfaDirection = null;           // the layout the shown drawing was made for

async function main() {
  $("job-id").textContent = jobId;
  document.title = `Job ${jobId} · ATIG-DIRL`;
  const fromLink = tokenFromFragment();
  if (fromLink) {
    if (isDemonstratorToken(fromLink)) sessionStorage.setItem(tokenKey, fromLink);
    else adminToken.set(fromLink);
  }
  const t = fromLink || sessionStorage.getItem(tokenKey) || adminToken.get();
  if (!t) { askToken(); return; }
  await begin(t);
}

function askToken(message) {
  askTokenForm(message, async (t) => {
    if (t.startsWith(`${jobId}.`)) sessionStorage.setItem(tokenKey, t); else adminToken.set(t);
    await begin(t);
  });
  $("auth-token").focus();
}

const isDemonstratorToken = (t) => t.startsWith(`${jobId}.`);

async function begin(t) {
  token = t;
  api = new Api(t);
  try {
    job = await api.get(`/api/jobs/${encodeURIComponent(jobId)}`);
  } catch (err) {
    if (err instanceof ApiError && (err.status === 401 || err.status === 403 || err.status === 404)) {
      if (isDemonstratorToken(t)) sessionStorage.removeItem(tokenKey); else if (err.status !== 404) adminToken.clear();
      askToken(err.status === 404 ? `There is no job ${jobId}.` : `That token does not open this job (${err.message}).`);
      return;
    }
    throw err;
  }
  $("auth-card").hidden = true;
  for (const id of ["summary-card", "questions-card", "curve-card", "dfa-card", "demo-card", "link-card", "history-card", "events-card"]) {
    $(id).hidden = false;
  }
  setupLink();
  setupNamed();
  map = await api.get(`/api/maps/${encodeURIComponent(job.map_id)}`);
  useWorld(map.world);
  demoView = new MapView($("demo-map"), map, { maxCell: 28, minCell: 3 });
  $("demo-legend").append(legend());
  $("dfa-legend").append(legend());
  setupControls();
  absorbHistory(job.history);
  renderJob();
  await Promise.all([loadHypotheses(), loadDemonstrations()]);
  drawCurve();
  drawQuestions();
  window.addEventListener("resize", () => {
    clearTimeout(refitTimer);
    refitTimer = setTimeout(() => {
      if (shownIteration != null && wantedDirection() !== dfaDirection) showHypothesis(shownIteration);
      else fitDfa();
    }, 200);
  });
  stream();
}
let refitTimer = 0;

// -- the live stream -----------------------------------------------------------------------------
function streamState(state) {
  const s = $("stream-state");
  s.className = `stream ${state}`;
  s.textContent = { live: "● live", ended: "stream ended (job finished)", reconnecting: "reconnecting…", busy: "waiting for a free stream (other tabs hold them)…", error: "stream error" }[state] || state;
}

async function stream() {
  try {
    await api.events(jobId, onEvent, { after: 0, onState: streamState });
  } catch (err) {
    logEvent(null, "error", `The event stream failed: ${err.message}`);
  }
  await refreshJob();
}

function onEvent({ id, event, data }) {
  const d = data && typeof data === "object" ? data : {};
  switch (event) {
    case EventKind.STATUS:
      // a finished job stays finished: these are its history, replayed as the page opens
      if (job && !FINISHED.includes(job.status)) {
        job.status = d.status || job.status;
        job.phase = d.phase || job.phase;
        job.stage = d.stage || job.stage;
        renderJob();
      }
      logEvent(id, "status", `${d.status}: ${d.phase}`);
      break;
    case EventKind.QUERY:
      logEvent(id, "query", d.kind === QueryKind.DEMONSTRATE ? "asks for a free demonstration" : "asks", d.word);
      askedN++;
      timeline.push({ asked: askedN, answered: answeredN });
      drawQuestionsSoon();
      scheduleRefresh();
      break;
    case EventKind.ANSWER:
      answeredN++;
      timeline.push({ asked: askedN, answered: answeredN });
      drawQuestionsSoon();
      logEvent(id, "answer", d.accepted ? `answered yes (${d.demonstrations} demonstration${d.demonstrations === 1 ? "" : "s"})` : "answered no",
        d.kind === QueryKind.DEMONSTRATE ? null : d.word);
      scheduleRefresh(true);
      break;
    case EventKind.PROGRESS: {
      const it = d.iteration;
      if (!curves.has(it)) curves.set(it, new Map());
      curves.get(it).set(d.step, d.success_ratio);
      if (job && !FINISHED.includes(job.status)) { job.success_ratio = d.success_ratio; renderJob(); }
      drawCurve();
      logEvent(id, "progress", `iteration ${it}, step ${d.step}: success ratio ${fmtRatio(d.success_ratio)}`);
      break;
    }
    case EventKind.HYPOTHESIS:
      states.set(d.iteration, d.states);
      hypMarks.push({ at: timeline.length, iteration: d.iteration });
      drawQuestionsSoon();
      logEvent(id, "hypothesis", `hypothesis ${d.iteration}: ${d.states} states`);
      loadHypotheses();
      break;
    case EventKind.FINISHED:
      logEvent(id, "finished", `finished: ${d.status}${d.reason ? ` (${d.reason})` : ""}${d.error ? ` (${d.error})` : ""}`);
      scheduleRefresh(true);
      break;
    case EventKind.EFFORT:
      if (job && !FINISHED.includes(job.status)) { job.effort = d; renderJob(); }
      break;
    case EventKind.CONFLICT:
      logEvent(id, "conflict", `conflicting answers: ${d.reason}`);
      break;
    default:
      logEvent(id, event, typeof data === "string" ? data : JSON.stringify(data));
  }
}

function logEvent(id, kind, text, word) {
  const list = $("events");
  const item = el("li", { class: `ev-${kind}` },
    el("span", { class: `tag tag-${kind}`, text: kind }), " ", text, word ? " " : "", word ? wordChips(word, "word small") : null);
  if (id != null) item.dataset.eventId = String(id);
  list.prepend(item);
  while (list.children.length > 80) list.lastChild.remove();
}

function scheduleRefresh(withDemos = false) {
  if (withDemos) scheduleRefresh.demos = true;
  clearTimeout(refreshTimer);
  refreshTimer = setTimeout(async () => {
    const d = scheduleRefresh.demos;
    scheduleRefresh.demos = false;
    await refreshJob();
    if (d) await loadDemonstrations();
  }, 400);
}

async function refreshJob() {
  try {
    job = await api.get(`/api/jobs/${encodeURIComponent(jobId)}`);
    absorbHistory(job.history);
    renderJob();
    drawCurve();
    drawQuestions(); // once the job has ended, what was never answered reads as withdrawn
    refreshPeople();
  } catch { /* the next event retries */ }
}

function absorbHistory(history) {
  for (const h of history || []) {
    if (!curves.has(h.iteration)) curves.set(h.iteration, new Map());
    const c = curves.get(h.iteration);
    for (const [stepN, ratio] of h.success_curve || []) c.set(stepN, ratio);
    if (h.states != null) states.set(h.iteration, h.states);
  }
  renderHistory(history || []);
}

// -- summary -------------------------------------------------------------------------------------
function effortText(e) {
  return e ? effortWords(e) : "-";
}

function renderJob() {
  if (!job) return;
  // what a finished job's DFA rests on (the conjecture check, "no other way", the W-method)
  $("dfa-rests").hidden = !job.confirmed_by;
  $("dfa-rests").textContent = job.confirmed_by ? `The final DFA rests on ${job.confirmed_by}.` : "";
  const st = $("st-status");
  st.textContent = "";
  st.append(el("span", { class: `badge status-${job.status}`, text: job.status }));
  $("st-method").textContent = job.method;
  $("st-iteration").textContent = String(job.iteration);
  const ratio = $("st-ratio");
  ratio.textContent = fmtRatio(job.success_ratio);
  const above = aboveTarget(job);
  ratio.className = above === true ? "ratio-ok" : above === false && FINISHED.includes(job.status) ? "ratio-low" : "";
  const kappa = job.params && job.params.kappa;
  $("st-target").textContent = kappa != null ? `target: above ${fmtRatio(kappa)}` : "";
  $("st-questions").textContent = `${job.questions_answered} answered of ${job.questions_asked} asked`;
  $("qs-asked").textContent = String(job.questions_asked);
  $("qs-answered").textContent = String(job.questions_answered);
  $("qs-open").textContent = String(Math.max(0, job.questions_asked - job.questions_answered));
  const v = verdict(job);
  const box = $("verdict");
  box.className = `verdict tone-${v.tone}`;
  box.dataset.status = job.status;
  $("verdict-title").textContent = v.title;
  $("verdict-text").textContent = v.text;
  $("verdict-next").textContent = v.next;
  $("verdict-next").hidden = !v.next;
  $("st-effort").textContent = effortText(job.effort);
  $("st-demos").textContent = String(demos.length);
  $("st-phase").textContent = phaseWords(job.stage);
  $("st-phase").title = job.phase;
  noteOthersNeeded();
  $("cancel-btn").hidden = isDemonstratorToken(token) || FINISHED.includes(job.status);
  $("summary-card").dataset.status = job.status;
  if (FINISHED.includes(job.status)) drawQuestionsSoon(); // its note counts what was withdrawn
}

function renderHistory(history) {
  const body = $("history-body");
  body.textContent = "";
  if (!history.length) {
    body.append(el("tr", {}, el("td", { colspan: "5", class: "muted", text: "No iteration yet." })));
    return;
  }
  for (const h of history) {
    body.append(el("tr", {},
      el("td", { class: "num", text: String(h.iteration) }),
      el("td", { class: "num", text: h.states == null ? "—" : String(h.states) }),
      el("td", { class: "num", text: String(h.training_steps ?? 0) }),
      el("td", { class: "num", text: fmtRatio(h.success_ratio) }),
      el("td", {}, h.counterexample ? wordChips(h.counterexample, "word small") : el("span", { class: "muted", text: "none" }),
        h.counterexample_source ? el("span", { class: "muted small", text: ` from ${h.counterexample_source}` }) : null),
    ));
  }
}

// -- the success-ratio curve ---------------------------------------------------------------------
function drawCurve() {
  const box = $("curve");
  const W = 640, H = 260, L = 44, R = 16, T = 14, B = 36;
  const its = [...curves.keys()].filter((k) => curves.get(k).size).sort((a, b) => a - b);
  let maxStep = 1;
  let total = 0;
  for (const k of its) for (const s of curves.get(k).keys()) { maxStep = Math.max(maxStep, s); total++; }
  const x = (s) => L + (s / maxStep) * (W - L - R);
  const y = (v) => T + (1 - v) * (H - T - B);
  const ns = "http://www.w3.org/2000/svg";
  const svg = document.createElementNS(ns, "svg");
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.setAttribute("class", "curve-svg");
  svg.dataset.points = String(total);
  svg.dataset.iterations = String(its.length);
  const add = (tag, attrs, text) => {
    const n = document.createElementNS(ns, tag);
    for (const [k, v] of Object.entries(attrs)) n.setAttribute(k, String(v));
    if (text != null) n.textContent = text;
    svg.append(n);
    return n;
  };
  for (const v of [0, 0.25, 0.5, 0.75, 1]) {
    add("line", { x1: L, x2: W - R, y1: y(v), y2: y(v), class: "gridline" });
    add("text", { x: L - 8, y: y(v) + 4, "text-anchor": "end", class: "axis-label" }, `${Math.round(v * 100)}%`);
  }
  const ticks = niceTicks(maxStep);
  for (const s of ticks) {
    add("line", { x1: x(s), x2: x(s), y1: H - B, y2: H - B + 4, class: "axis" });
    add("text", { x: x(s), y: H - B + 17, "text-anchor": "middle", class: "axis-label" }, String(s));
  }
  add("line", { x1: L, x2: W - R, y1: H - B, y2: H - B, class: "axis" });
  add("text", { x: (L + W - R) / 2, y: H - 4, "text-anchor": "middle", class: "axis-title" }, "training step");
  const kappa = job && job.params && job.params.kappa != null ? job.params.kappa : null;
  if (kappa != null) {
    add("line", { x1: L, x2: W - R, y1: y(kappa), y2: y(kappa), class: "kappa" });
    add("text", { x: L + 6, y: y(kappa) + 14, "text-anchor": "start", class: "kappa-label" }, `κ = ${kappa} (target)`);
  }
  const leg = $("curve-legend");
  leg.textContent = "";
  // the newest iteration first, older ones (dashed) over it, so identical curves stay visible
  [...its.entries()].reverse().forEach(([i, k]) => {
    const color = SERIES[i % SERIES.length];
    const pts = [...curves.get(k).entries()].sort((a, b) => a[0] - b[0]);
    const line = add("polyline", { points: pts.map(([s, v]) => `${x(s).toFixed(1)},${y(v).toFixed(1)}`).join(" "), class: "series" });
    line.style.stroke = color;
    if (i < its.length - 1) line.classList.add("older");
    line.dataset.iteration = String(k);
    for (const [s, v] of pts) {
      const c = add("circle", { cx: x(s).toFixed(1), cy: y(v).toFixed(1), r: 3.2, class: "dot" });
      c.style.fill = color;
      const title = document.createElementNS(ns, "title");
      title.textContent = `iteration ${k}, step ${s}: ${fmtRatio(v)}`;
      c.append(title);
    }
  });
  its.forEach((k, i) => {
    const sw = el("span", { class: `swatch line${i < its.length - 1 ? " older" : ""}` });
    sw.style.setProperty("--c", SERIES[i % SERIES.length]);
    const n = states.get(k);
    leg.append(el("span", { class: "legend-item" }, sw, `iteration ${k}${n ? ` · ${n}-state DFA` : ""}`));
  });
  if (!its.length) add("text", { x: (L + W - R) / 2, y: (T + H - B) / 2, "text-anchor": "middle", class: "empty" }, "No training yet");
  box.textContent = "";
  box.append(svg);
  $("curve-note").textContent = total ? `${total} measurement${total === 1 ? "" : "s"}` : "";
  box.setAttribute("aria-label", its.length
    ? `Success ratio per training step; latest ${fmtRatio(job && job.success_ratio)}`
    : "No training yet");
}

function niceTicks(max) {
  const raw = max / 5;
  const mag = 10 ** Math.floor(Math.log10(Math.max(raw, 1)));
  const stepN = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw) || mag;
  const out = [];
  for (let s = 0; s <= max + 1e-9; s += stepN) out.push(Math.round(s));
  return out;
}

// -- questions over the job ----------------------------------------------------------------------
let questionsTimer = 0;
function drawQuestionsSoon() {
  clearTimeout(questionsTimer);
  questionsTimer = setTimeout(drawQuestions, 150); // a replayed history draws once
}

function drawQuestions() {
  const W = 640, H = 190, L = 40, R = 12, T = 16, B = 24;
  const n = timeline.length;
  const top = Math.max(1, ...timeline.map((p) => p.asked));
  const x = (i) => L + (n > 1 ? i / (n - 1) : 0) * (W - L - R);
  const y = (v) => T + (1 - v / top) * (H - T - B);
  const ns = "http://www.w3.org/2000/svg";
  const svg = document.createElementNS(ns, "svg");
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.setAttribute("class", "q-chart-svg");
  svg.dataset.asked = String(askedN);
  svg.dataset.answered = String(answeredN);
  svg.dataset.hypotheses = String(hypMarks.length);
  const add = (tag, attrs, text) => {
    const node = document.createElementNS(ns, tag);
    for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
    if (text != null) node.textContent = text;
    svg.append(node);
    return node;
  };
  for (const v of niceTicks(top)) {
    add("line", { x1: L, x2: W - R, y1: y(v), y2: y(v), class: "gridline" });
    add("text", { x: L - 6, y: y(v) + 4, "text-anchor": "end", class: "axis-label" }, String(v));
  }
  add("line", { x1: L, x2: W - R, y1: H - B, y2: H - B, class: "axis" });
  for (const m of hypMarks) {
    const at = x(Math.min(Math.max(m.at - 1, 0), Math.max(n - 1, 0)));
    add("line", { x1: at, x2: at, y1: T - 4, y2: H - B, class: "hyp" });
    add("text", { x: at + 3, y: T + 6, class: "hyp-label" }, `H${m.iteration}`);
  }
  const line = (key, cls) => {
    if (!n) return;
    const pts = timeline.map((p, i) => `${x(i).toFixed(1)},${y(p[key]).toFixed(1)}`);
    add("polyline", { points: pts.join(" "), class: cls });
  };
  line("asked", "asked");
  line("answered", "answered");
  if (!n) add("text", { x: (L + W - R) / 2, y: (T + H - B) / 2, "text-anchor": "middle", class: "empty" }, "No questions yet");
  const box = $("q-chart");
  box.textContent = "";
  box.append(svg);
  box.setAttribute("aria-label", `Questions over the job: ${askedN} put, ${answeredN} answered, ${hypMarks.length} hypotheses so far`);
  // a finished job has no open question: what was put and never answered, the learner withdrew
  const withdrawn = job && FINISHED.includes(job.status) ? Math.max(0, askedN - answeredN) : 0;
  $("qs-note").textContent = !n ? ""
    : `${askedN} put, ${answeredN} answered${withdrawn ? `, ${withdrawn} withdrawn unanswered (no longer needed)` : ""}`;
}

// -- hypotheses ----------------------------------------------------------------------------------
/** The task as a hypothesis has it, in words (from the server's `description`). */
function describeInto(box, h, chips = true) {
  box.textContent = "";
  const d = h && h.description;
  if (!d) {
    box.append(el("span", { class: "muted", text: h ? "This hypothesis could not be put in words; the drawing has it all." : "No hypothesis yet." }));
    return;
  }
  box.append(d.text);
  if (chips && d.ways.length) {
    const list = el("ul", { class: "ways", "aria-label": "Ways to complete the task" });
    for (const w of d.ways) list.append(el("li", {}, wordChips(w, "word small")));
    box.append(list);
  }
  if (!d.exact) box.append(el("span", { class: "muted small", text: " (A summary: the drawing below has everything.)" }));
}

function wantedDirection() {
  return $("dfa").clientWidth && $("dfa").clientWidth < 520 ? "TB" : "LR";
}

/** Fit the drawing to its box, but never with labels under 12 px: it scrolls instead. */
function fitDfa() { fitDrawing($("dfa")); }

async function loadHypotheses() {
  try {
    hypotheses = await api.get(`/api/jobs/${encodeURIComponent(jobId)}/hypotheses`);
  } catch { return; }
  const sel = $("dfa-select");
  const prev = sel.value;
  sel.textContent = "";
  for (const h of hypotheses) {
    const n = h.dfa.states ? h.dfa.states.length : "?";
    sel.append(el("option", { value: String(h.iteration), text: `${h.iteration} · ${n} states${h === hypotheses[hypotheses.length - 1] ? " (current)" : ""}` }));
  }
  sel.disabled = !hypotheses.length;
  if (!hypotheses.length) return;
  const newest = hypotheses[hypotheses.length - 1];
  describeInto($("guess-text"), newest, false);
  $("guess").dataset.iteration = String(newest.iteration);
  const want = pinned != null ? pinned : hypotheses[hypotheses.length - 1].iteration;
  sel.value = String(want);
  if (sel.value !== prev || shownIteration !== want) await showHypothesis(want);
}

async function showHypothesis(iteration) {
  const h = hypotheses.find((x) => x.iteration === iteration);
  if (!h) return;
  shownIteration = iteration;
  describeInto($("dfa-words-text"), h);
  const direction = wantedDirection();
  let text;
  try {
    text = await api.text(`/api/jobs/${encodeURIComponent(jobId)}/hypotheses/${iteration}.svg`,
      { query: { direction } });
  } catch (err) {
    $("dfa").textContent = `Could not draw hypothesis ${iteration}: ${err.message}`;
    return;
  }
  if (shownIteration !== iteration) return;
  const svg = safeSvg(text);
  if (!svg) { $("dfa").textContent = "The server sent no drawing."; return; }
  const doc = svg.ownerDocument;
  const dfa = h.dfa;
  svg.querySelectorAll("g.state").forEach((g) => {
    const name = g.getAttribute("data-state");
    if (name === dfa.initial) g.classList.add("initial");
    const acc = g.classList.contains("accepting");
    const title = doc.createElementNS("http://www.w3.org/2000/svg", "title");
    title.textContent = `state ${name}${acc ? " (accepting: task complete)" : ""}${name === dfa.initial ? " (initial)" : ""}`;
    g.prepend(title);
  });
  // colour the edge labels by region type (the drawing names them as the map's world does)
  const regions = shownWorld().regions;
  svg.querySelectorAll("text").forEach((t) => {
    if (t.closest("g.state")) return;
    const parts = t.textContent.split(",");
    const syms = parts.map(symbolOf);
    if (syms.some((k) => k < 0)) return;
    t.textContent = "";
    parts.forEach((p, i) => {
      const span = doc.createElementNS("http://www.w3.org/2000/svg", "tspan");
      span.textContent = (i ? "," : "") + p;
      span.setAttribute("fill", regions[syms[i]].color);
      span.setAttribute("font-weight", "600");
      t.append(span);
    });
  });
  svg.removeAttribute("width");
  svg.removeAttribute("height");
  svg.setAttribute("role", "img");
  svg.setAttribute("aria-label", `Hypothesis ${iteration}: ${dfa.states.length} states, initial ${dfa.initial}, accepting ${dfa.accepting.join(", ") || "none"}`);
  const box = $("dfa");
  box.textContent = "";
  box.append(document.importNode(svg, true));
  box.dataset.iteration = String(iteration);
  box.dataset.layout = svg.getAttribute("data-layout") || "";
  dfaDirection = direction;
  box.dataset.direction = direction;
  fitDfa();
  const it = (job.history || []).find((x) => x.iteration === iteration);
  $("dfa-info").textContent = `${dfa.states.length} states · accepting: ${dfa.accepting.join(", ") || "none"}` +
    (it && it.success_ratio != null ? ` · success ratio ${fmtRatio(it.success_ratio)}` : "");
}

// -- demonstrations ------------------------------------------------------------------------------
async function loadDemonstrations() {
  try {
    demos = await api.get(`/api/jobs/${encodeURIComponent(jobId)}/demonstrations`);
  } catch { return; }
  const sel = $("demo-select");
  const prev = sel.value;
  sel.textContent = "";
  demos.forEach((d, i) => {
    sel.append(el("option", { value: String(i), text: `${i + 1}. from (${d.start[0]}, ${d.start[1]}), ${d.actions.length} steps: ${d.word.map((k) => shownWorld().regions[k]?.name ?? k).join(" → ") || "ε"}` }));
  });
  sel.disabled = !demos.length;
  $("demo-play").disabled = !demos.length;
  $("st-demos").textContent = String(demos.length);
  if (!demos.length) {
    $("demo-word").textContent = "No demonstrations yet.";
    return;
  }
  sel.value = prev && Number(prev) < demos.length ? prev : "0";
  showDemo(Number(sel.value), false);
}

function showDemo(i, animate) {
  const d = demos[i];
  if (!d) return;
  clearInterval(animTimer);
  const rp = replay(map, d.start, d.actions);
  const box = $("demo-word");
  box.textContent = "";
  box.append(el("span", { class: "muted small", text: `Demonstration ${i + 1} produced ` }), wordChips(d.word, "word"));
  if (!animate) {
    demoView.set({ path: rp.states, agent: rp.states[rp.states.length - 1] });
    return;
  }
  let t = 0;
  const delay = Math.max(40, Math.min(180, 4000 / Math.max(rp.states.length, 1)));
  animTimer = setInterval(() => {
    t++;
    demoView.set({ path: rp.states.slice(0, t + 1), agent: rp.states[Math.min(t, rp.states.length - 1)] });
    if (t >= rp.states.length - 1) clearInterval(animTimer);
  }, delay);
  demoView.set({ path: rp.states.slice(0, 1), agent: rp.states[0] });
}

// -- controls and the demonstrator link ----------------------------------------------------------
function setupControls() {
  $("dfa-select").onchange = () => {
    const it = Number($("dfa-select").value);
    const newest = hypotheses.length ? hypotheses[hypotheses.length - 1].iteration : null;
    pinned = it === newest ? null : it;
    showHypothesis(it);
  };
  $("demo-select").onchange = () => showDemo(Number($("demo-select").value), true);
  $("demo-play").onclick = () => showDemo(Number($("demo-select").value), true);
  $("cancel-btn").onclick = async () => {
    if (!confirm(`Cancel job ${jobId}?`)) return;
    try { job = await api.post(`/api/jobs/${encodeURIComponent(jobId)}/cancel`); renderJob(); }
    catch (err) { $("st-error").hidden = false; $("st-error").textContent = `Could not cancel: ${err.message}`; }
  };
}

function setupLink() {
  const known = answerLinks.get(jobId) || (isDemonstratorToken(token) ? answerUrlFor(jobId, token) : null);
  if (known) showLink(known);
  $("link-form").onsubmit = (ev) => {
    ev.preventDefault();
    const t = $("link-token").value.trim();
    const err = $("link-error");
    if (!isDemonstratorToken(t)) {
      err.hidden = false;
      err.textContent = `A demonstrator token for this job starts with “${jobId}.”.`;
      return;
    }
    err.hidden = true;
    const url = answerUrlFor(jobId, t);
    answerLinks.set(jobId, url);
    showLink(url);
    $("link-token").value = "";
  };
  $("link-copy").onclick = async () => {
    try { await navigator.clipboard.writeText($("link-url").value); } catch { $("link-url").select(); document.execCommand("copy"); }
    $("link-copy").textContent = "Copied";
    setTimeout(() => { $("link-copy").textContent = "Copy"; }, 1500);
  };
}

/** With min_demonstrators above 1: say when the job waits for another person's answer. */
async function noteOthersNeeded() {
  const k = job && job.params && job.params.min_demonstrators;
  const box = $("st-others");
  if (!k || k < 2 || job.status !== JobStatus.WAITING) { box.hidden = true; return; }
  let open;
  try {
    open = await api.get(`/api/jobs/${encodeURIComponent(jobId)}/queries`, { query: { status: "open" } });
  } catch { return; }
  const n = open.filter((q) => q.waits_for_another).length;
  box.hidden = !n;
  box.textContent = n ? `${n === 1 ? "One question waits" : `${n} questions wait`} for another person's answer: this job asks every word of ${k} different people. Issue a link for each below.` : "";
}

/** What one person gave the job, and how far the job trusts them, in words. */
function personCounts(p) {
  if (!p.answers && !p.demonstrations) return "no answers yet";
  const parts = [`${p.answers} answer${p.answers === 1 ? "" : "s"}`,
    `${p.demonstrations} demonstration${p.demonstrations === 1 ? "" : "s"}`];
  if (p.error_rate != null) parts.push(`wrong about ${Math.round(p.error_rate * 1000) / 10}% of the time (estimated)`);
  parts.push(`${p.against_belief} against what the job believes`);
  return parts.join(", ");
}

/** Redraws the people list (set once the admin's list is on the page). */
let refreshPeople = () => {};

/** With the admin token: named links, one per person (issued again: a new one, the old revoked). */
async function setupNamed() {
  if (isDemonstratorToken(token)) return;
  const path = `/api/jobs/${encodeURIComponent(jobId)}/demonstrators`;
  const list = async () => {
    const people = await api.get(path);
    const ul = $("named-list");
    ul.textContent = "";
    for (const p of people) {
      const li = el("li", { "data-name": p.name }, el("span", { text: p.name }), " ",
        el("span", { class: "muted small person-counts", text: personCounts(p) }));
      if (p.issued_at) {  // a named link (the job creator's token and the admin have none to renew)
        li.append(" ", el("span", { class: "muted small", text: `link issued ${new Date(p.issued_at).toLocaleString()}` }), " ",
          el("button", { class: "btn small", type: "button", "aria-label": `A new link for ${p.name}`, text: "New link",
            onclick: () => issue(p.name) }));
      }
      ul.append(li);
    }
  };
  refreshPeople = () => list().catch(() => { /* the next refresh tries again */ });
  const issue = async (name) => {
    const err = $("link-error");
    try {
      const got = await api.post(path, { name });
      err.hidden = true;
      showLink(got.answer_url, `The link for ${got.name} (the one before it no longer works):`);
      await list();
    } catch (e) {
      err.hidden = false;
      err.textContent = `Could not issue a link for ${name}: ${e.message}`;
    }
  };
  $("named").hidden = false;
  $("named-form").onsubmit = (ev) => {
    ev.preventDefault();
    const name = $("named-name").value.trim();
    if (name) issue(name);
    $("named-name").value = "";
  };
  try { await list(); } catch { /* shown again on the next issue */ }
}

function showLink(url, text = "Hand this link to the person who answers the questions.") {
  $("link-known").querySelector("p").textContent = text;
  $("link-known").hidden = false;
  $("link-url").value = url;
  $("link-open").href = url;
}

main();
