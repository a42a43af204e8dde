// The demonstrator's page: lease a question, fly the agent through the subgoals (keys, on-screen
// arrows, swipes), answer. The lease is handed back when the page is hidden or closed and taken
// back when it shows again; input is ignored for a moment after a new question appears.
import {
  Api, ApiError, adminToken, demonstratorName, describeDetail, el, fitDrawing, safeSvg, tokenFromFragment,
} from "./api.js";
import {
  MapView, blocked, centralFreeCell, legend, movesOf, planRoute, progress, regionChip, regionName, replay, step,
  useWorld, wordWords,
} from "./map.js";
import { mapWords, nearWords } from "./describe.js";
import { effortWords, purposeWords, verdict } from "./status.js";
import { FINISHED, JobStatus, KINDS, QueryKind, Reason } from "./vocabulary.js";

const $ = (id) => document.getElementById(id);
const jobId = decodeURIComponent(location.pathname.replace(/\/+$/, "").split("/").pop());
const tokenKey = `atig.token.${jobId}`;
const jobPath = `/api/jobs/${encodeURIComponent(jobId)}`;
const KEYMOVES = {
  ArrowUp: "up", ArrowDown: "down", ArrowLeft: "left", ArrowRight: "right",
  w: "up", s: "down", a: "left", d: "right", W: "up", S: "down", A: "left", D: "right",
  // the diagonals of an 8-move world
  q: "up-left", e: "up-right", z: "down-left", c: "down-right",
  Q: "up-left", E: "up-right", Z: "down-left", C: "down-right",
};
/** The numeric keypad by position, whether Num Lock is on or off. */
const PADMOVES = {
  Numpad8: "up", Numpad2: "down", Numpad4: "left", Numpad6: "right",
  Numpad7: "up-left", Numpad9: "up-right", Numpad1: "down-left", Numpad3: "down-right",
};
let moves = [];          // the map's world's moves
let walled = false;      // whether any cell of the map blocks
/** Input is ignored this long after a new question appears (a double tap can't answer it). */
const GUARD_MS = 400;
const coarse = window.matchMedia("(pointer: coarse)");

// How each kind of query is put to the person comes from the server (`KINDS`: its label, question
// and what yes and no mean); an unknown kind is shown but not answered.

let api = null;
let token = null;
let job = null;
let map = null;
let view = null;
let query = null;        // the leased question
let rec = null;          // {start, actions} being recorded
let cursor = null;       // start-cell cursor before the recording starts
let saved = [];          // kept demonstrations (when several are wanted)
let route = null;        // a planned route for the word
let showRoute = false;
let recordOpen = false;  // the recording controls are shown
let busy = false;
let leaseLoop = 0;
let leaseAbort = null;   // the pending long poll
let renewTimer = 0;
let released = null;     // the id of the question handed back while the page was hidden
let armedAt = 0;         // input counts from this time on (performance.now())
let finished = false;
let reviewing = null;    // the demonstrations shown back to the person before they are sent
let handedOn = null;     // {id, seq}: the question last handed on as "not sure"
const mine = [];         // {id, seq, what, back}: this page's recent answers, newest first
const MINE_SHOWN = 5;

/** On a touch screen the page names no keys. */
function touch() { return coarse.matches; }

function show(id, on) { $(id).hidden = !on; }

function log(text, cls = "") {
  const item = el("li", { class: cls }, el("time", { text: new Date().toLocaleTimeString() }), " ", text);
  const list = $("log");
  list.prepend(item);
  while (list.children.length > 40) list.lastChild.remove();
}

function setError(msg, head = "Not accepted: ") {
  const box = $("answer-error");
  box.textContent = "";
  delete box.dataset.step;
  if (!msg) {
    box.hidden = true;
    if (view) view.state.errorCell = null;
    return;
  }
  box.hidden = false;
  box.append(el("strong", { text: head }), msg);
  requestAnimationFrame(keepPadClear);
}

/** The answer bar is fixed at the bottom and grows with a message: the arrows stay above it. */
function keepPadClear() {
  const pad = $("pad");
  if (pad.hidden) return;
  const over = pad.getBoundingClientRect().bottom - $("answer-card").getBoundingClientRect().top;
  if (over > 0) {
    document.body.style.paddingBottom = `${$("answer-card").offsetHeight + 16}px`;
    window.scrollBy(0, over + 8);
  }
}

/** A message from the server in the page's words: region names for words, a cell by row and
 * column, the answer buttons' labels for `accepted`, no 0-based demonstration prefix. */
function plainWords(text, kind = null) {
  if (!text) return "";
  const spec = kind && KINDS[kind];
  return String(text)
    .replace(/^demonstration \d+: /, "")
    .replace(/start cell \[(\d+), (\d+)\]/g, "start cell (row $1, column $2)")
    .replace(/\[(\d+(?:, \d+)*)\]/g, (_, list) => list.split(", ").map((k) => regionName(Number(k))).join(", then "))
    .replace(/\[\]/g, "no region")
    .replace(/answer accepted=false/g, `answer “${spec && spec.no ? spec.no : "no"}”`)
    .replace(/accepted=false/g, `“${spec && spec.no ? spec.no : "no"}”`)
    .replace(/accepted=true/g, `“${spec ? spec.yes : "yes"}”`)
    .replace(/"confirmed": true/g, "a confirmation")
    .replace(/would be True\b/g, "would complete the task").replace(/would be False\b/g, "would not complete the task")
    .replace(/completed_at/g, "the subgoal count");
}

function setStatus(msg, pending = false) {
  const box = $("answer-status");
  box.textContent = msg || "";
  box.classList.toggle("pending", pending);
}

// -- start ---------------------------------------------------------------------------------------
async function main() {
  const fromLink = tokenFromFragment();
  if (fromLink) sessionStorage.setItem(tokenKey, fromLink);
  const t = fromLink || sessionStorage.getItem(tokenKey) || adminToken.get();
  if (!t) { askToken(); return; }
  await begin(t);
}

function askToken(message) {
  show("auth-card", true);
  show("waiting-card", false);
  if (message) $("auth-card").querySelector("p").textContent = message;
  $("auth-form").onsubmit = async (ev) => {
    ev.preventDefault();
    const t = $("auth-token").value.trim();
    if (!t) return;
    sessionStorage.setItem(tokenKey, t);
    show("auth-card", false);
    await begin(t);
  };
  $("auth-token").focus();
}

async function begin(t) {
  token = t;
  api = new Api(t);
  try {
    job = await api.get(jobPath);
    map = await api.get(`/api/maps/${encodeURIComponent(job.map_id)}`);
  } catch (err) {
    if (err instanceof ApiError && (err.status === 401 || err.status === 403)) {
      sessionStorage.removeItem(tokenKey);
      askToken(`That token does not open this job (${err.message}). Paste the token from your link.`);
      return;
    }
    showWaiting("Could not load the job", err.message);
    return;
  }
  showJob(job);
  $("instructions-text").textContent = job.instructions || "";
  show("instructions", !!job.instructions);
  const look = useWorld(map.world);
  moves = look.moves;
  walled = map.grid.some((row) => row.some((o) => look.objects[o].blocks));
  $("legend-slot").append(legend());
  $("map-desc").textContent = mapWords(map);
  showMoves();
  // the map, its controls and the answer bar fit on one screen
  view = new MapView($("map"), map, {
    maxCell: 44, fitHeight: () => window.innerHeight - Math.max($("answer-card").offsetHeight, 80) - 250,
  });
  $("map").setAttribute("aria-label", `Grid map, ${map.height} rows by ${map.width} columns. ` +
    `Use the arrow keys or W A S D${moves.length === 8 ? " (Q E Z C for the diagonals)" : ""} to move the agent; ` +
    "click or tap a cell to start there.");
  wire();
  keepBarClear();
  nextQuery();
}

/** The pad, the keys help and the hints show the world's moves: the diagonals only in an 8-move world. */
function showMoves() {
  const diagonal = moves.length === 8;
  const pad = $("pad").querySelector(".dpad");
  pad.classList.toggle("diagonal", diagonal);
  for (const n of document.querySelectorAll(".if-diagonal")) n.hidden = !diagonal;
  if (!diagonal) return;
  const arrows = { "up-left": "◤", "up-right": "◥", "down-left": "◣", "down-right": "◢" };
  for (const [mv, arrow] of Object.entries(arrows)) {
    pad.append(el("button", { class: `btn pad-btn pad-${mv}`, type: "button", "data-move": mv,
      "aria-label": `Move ${mv.replace("-", " and ")}`, text: arrow }));
  }
}

function showJob(j) {
  job = j;
  const info = $("job-info");
  info.textContent = "";
  info.append(el("span", { class: "muted", text: "Job " }), el("code", { text: j.id }),
    el("span", { class: `badge status-${j.status}`, text: j.status }),
    el("span", { class: "muted small", text: `${j.questions_answered} answered` }));
  $("effort").textContent = j.effort ? `Your effort so far: ${effortWords(j.effort)}.` : "";
}

function showWaiting(title, text, next = "") {
  show("waiting-card", true);
  show("question", false);
  show("record-card", false);
  show("pad", false);
  show("pad-hint", false);
  $("waiting-title").textContent = title;
  // signed in, or the question gone: the focus goes where the page now speaks, never the body
  if (document.activeElement === document.body || !document.activeElement) $("waiting-title").focus({ preventScroll: true });
  $("waiting-text").textContent = text;
  $("waiting-next").textContent = next;
  $("waiting-next").hidden = !next;
  show("waiting-spinner", !finished);
  // the answer buttons stay where they are (disabled) until the next question
  show("answer-card", !finished);
  $("btn-yes").disabled = true;
  $("btn-no").disabled = true;
  $("btn-unsure").disabled = true;
}

function showFinished(j) {
  finished = true;
  const v = verdict(j);
  const ok = j.status === JobStatus.SUCCEEDED;
  showWaiting(`The job has ${j.status}`, `${v.text}${ok ? " Thank you: there is nothing more to answer." : ""}`,
    ok ? "" : v.next);
  $("waiting-card").dataset.status = j.status;
  log(`The job ${j.status}.`);
}

// -- leasing -------------------------------------------------------------------------------------
const leasePath = `${jobPath}/queries/lease`;

async function nextQuery() {
  const mine = ++leaseLoop;
  clearTimeout(renewTimer);
  query = null;
  released = null;
  render();
  showWaiting("Waiting for the next question…",
    "The server is working (asking, or training the reward network). The next question appears here by itself.");
  try {
    const j = await api.get(jobPath);
    if (mine !== leaseLoop) return;
    showJob(j);
    if (FINISHED.includes(j.status)) { showFinished(j); return; }
  } catch { /* the lease loop below retries */ }
  let failures = 0;
  while (mine === leaseLoop) {
    if (document.visibilityState === "hidden") return; // taken up again when the page shows
    showHeld(mine);
    const ctl = new AbortController();
    leaseAbort = ctl;
    try {
      const got = await api.post(leasePath, undefined,
        { query: { wait: 20, demonstrator: demonstratorName(jobId) }, signal: ctl.signal });
      failures = 0;
      if (mine !== leaseLoop) { if (got) handBackNow(got.id); return; }
      if (got) { present(got); return; }
      const j = await api.get(jobPath);
      showJob(j);
      if (FINISHED.includes(j.status)) { showFinished(j); return; }
      $("waiting-text").textContent = `The job is ${j.status}: ${j.phase}.`;
    } catch (err) {
      if (mine !== leaseLoop || ctl.signal.aborted) return;
      failures++;
      $("waiting-text").textContent = `Lost the connection (${err.message}); trying again…`;
      await new Promise((r) => setTimeout(r, Math.min(1000 * 2 ** failures, 15000)));
    }
  }
}

/** While waiting: the open questions other devices hold, and until when (a device that vanished
 * holds its question until its lease runs out; then it comes here). */
async function showHeld(mine) {
  let open;
  try {
    open = await api.get(`${jobPath}/queries`, { query: { status: "open" } });
  } catch { return; }
  if (mine !== leaseLoop || query) return;
  const me = `/${demonstratorName(jobId)}`;
  const now = Date.now();
  const held = open.map((q) => ({ q, until: expiresAt(q) }))
    .filter(({ q, until }) => q.lease_holder && !q.lease_holder.endsWith(me) && until && until.getTime() > now);
  const box = $("waiting-held");
  const mineBack = handedOn && open.some((q) => q.id === handedOn.id && !held.some((h) => h.q.id === q.id));
  const others = open.filter((q) => q.needs_someone_else && !held.some((h) => h.q.id === q.id)).length;
  box.hidden = !held.length && !mineBack && !others;
  box.textContent = "";
  box.dataset.othersNeeded = String(others);
  if (others) {
    box.append(others === 1
      ? "One question waits for another person's answer: this job wants answers from more than one person on every word, and you have answered it already. "
      : `${others} questions wait for other people's answers: this job wants answers from more than one person on every word, and you have answered them already. `);
  }
  if (mineBack) {
    box.append(`You handed on question ${handedOn.seq}: it waits for someone else, and comes back to you after a while if nobody answers it. `);
  }
  if (!held.length) return;
  const last = new Date(Math.max(...held.map((h) => h.until.getTime())));
  box.append(held.length === 1
    ? `One question is being answered on another device, held for it until ${last.toLocaleTimeString()}; if it is not answered by then, it comes here.`
    : `${held.length} questions are being answered on other devices, held for them until ${last.toLocaleTimeString()} at the latest; any not answered by then come here.`);
  box.dataset.held = String(held.length);
}

function expiresAt(q) {
  const s = q.lease_expires_at;
  if (!s) return null;
  const d = new Date(/[zZ]|[+-]\d\d:?\d\d$/.test(s) ? s : `${s}Z`);
  return isNaN(d) ? null : d;
}

/** Renew the lease while the page is visible: a third of the time left, 5 to 60 s. */
function scheduleRenew() {
  clearTimeout(renewTimer);
  if (!query || document.visibilityState === "hidden") return;
  const until = expiresAt(query);
  const left = until ? until.getTime() - Date.now() : 60000;
  renewTimer = setTimeout(renew, Math.max(5000, Math.min(60000, left / 3)));
}

async function renew() {
  if (!query || document.visibilityState === "hidden") return;
  const held = query.id;
  let got;
  try {
    got = await api.post(leasePath, undefined, { query: { wait: 0, demonstrator: demonstratorName(jobId) } });
  } catch { got = undefined; }
  if (!query || query.id !== held) return;
  if (got && got.id === held) {
    query.lease_expires_at = got.lease_expires_at;
    $("question").dataset.leaseExpires = got.lease_expires_at;
    showMeta();
    if (got.repeat !== undefined || got.reason !== query.reason) { // (after a take-back)
      query.repeat = got.repeat;
      query.reason = got.reason;
      showReason(query);
    }
  } else if (got) {
    log("Your question went to someone else meanwhile; here is the next one.", "off");
    present(got);
    return;
  } // none: the server is catching up on answers; try again soon
  scheduleRenew();
}

/** "Not sure": the question goes back for someone else, and this page isn't offered it again
 * for a while (the server's ATIG_UNSURE_HOLD_SECONDS). */
async function unsure() {
  if (!query || busy) return;
  const q = query;
  busy = true;
  try {
    await api.post(`/api/queries/${encodeURIComponent(q.id)}/release`, { demonstrator: demonstratorName(jobId) },
      { query: { unsure: true } });
  } catch (err) {
    busy = false;
    setError(`could not hand the question on (${err.message}). Answer it, or try again.`);
    return;
  }
  busy = false;
  handedOn = { id: q.id, seq: q.seq };
  log(`Handed on (not sure): question ${q.seq} goes to someone else; you won't be asked it again for a while.`, "sent");
  setStatus("Handed on: someone else can answer that one. Here is the next.");
  nextQuery();
}

/** Release a lease with a beacon: it still goes out while the page closes. */
function handBackNow(queryId) {
  const url = `/api/queries/${encodeURIComponent(queryId)}/release`;
  // the token rides in the body: a beacon can't set an Authorization header
  const body = new URLSearchParams({ token, demonstrator: demonstratorName(jobId) });
  let sent = false;
  try { sent = navigator.sendBeacon(url, body); } catch { sent = false; }
  if (!sent) {
    fetch(url, { method: "POST", body, keepalive: true, headers: { Authorization: `Bearer ${token}` } })
      .catch(() => {});
  }
}

function onHidden() {
  clearTimeout(renewTimer);
  leaseLoop++;
  if (leaseAbort) leaseAbort.abort();
  if (query && released !== query.id && !busy) {
    handBackNow(query.id);
    released = query.id;
    log("Page hidden: your question is handed back until you return.");
  }
}

async function onVisible() {
  if (!api || finished) return;
  if (!query) { nextQuery(); return; }
  const held = query.id;
  const mine = ++leaseLoop;
  let got;
  try {
    got = await api.post(leasePath, undefined, { query: { wait: 0, demonstrator: demonstratorName(jobId) } });
  } catch { got = undefined; }
  if (mine !== leaseLoop || !query || query.id !== held) return;
  if (got && got.id === held) {
    query.lease_expires_at = got.lease_expires_at;
    $("question").dataset.leaseExpires = got.lease_expires_at;
    if (released === held) log("Back: the question is yours again.");
    released = null;
    showMeta();
    scheduleRenew();
  } else if (got) {
    log("While the page was hidden your question went to someone else; here is another.", "off");
    present(got);
  } else {
    nextQuery();
  }
}

// -- presenting a question -----------------------------------------------------------------------
function wantsRecording(q) {
  const kind = KINDS[q.kind];
  return !kind || !kind.word || kind.demonstration_required || q.demonstrations_wanted > 0;
}

function present(q) {
  query = q;
  released = null;
  reviewing = null;
  saved = [];
  rec = { start: null, actions: [] };
  route = q.word ? planRoute(map, q.word) : null;
  cursor = q.start || (route ? route.start : centralFreeCell(map));
  showRoute = false;
  recordOpen = wantsRecording(q);
  setError(null);
  show("waiting-card", false);
  show("question", true);
  show("answer-card", true);
  const kind = KINDS[q.kind];
  const box = $("question");
  box.dataset.queryId = q.id;
  box.dataset.kind = q.kind;
  box.dataset.word = q.word ? q.word.join(",") : "";
  box.dataset.leaseExpires = q.lease_expires_at || "";
  $("q-num").textContent = q.seq != null ? `${q.seq}` : "";
  $("q-kind").textContent = kind ? kind.label : q.kind;
  $("q-text").textContent = kind ? kind.ask
    : `This page can't answer a question of kind “${q.kind}” yet: answer it with the command line or the API.`;
  showNeed(q);
  showMeta();
  showHypothesis(q);
  $("btn-yes").innerHTML = "";
  $("btn-yes").append(kind ? kind.yes : "Answer", " ", el("kbd", { text: "Y" }));
  $("btn-yes").hidden = !kind;
  $("btn-no").innerHTML = "";
  $("btn-no").append(kind && kind.no ? kind.no : "Does not complete the task", " ", el("kbd", { text: "N" }));
  // a kind without a "no" keeps the button's place, so "yes" stays where it always is
  $("btn-no").classList.toggle("placeholder", !kind || !kind.no);
  $("btn-no").setAttribute("aria-hidden", String(!kind || !kind.no));
  log(q.kind === QueryKind.DEMONSTRATE ? "New question: show the task done."
    : q.word ? `New question: ${q.word.length ? wordWords(q.word) : "no subgoals"}.`
      : `New question (${q.kind}).`, "q");
  // visibly new, and deaf to input for a moment: a second tap meant for the last one is lost
  arm();
  box.classList.remove("fresh");
  void box.offsetWidth; // restart the highlight
  box.classList.add("fresh");
  render();
  revealQuestion();
  $("q-title").focus({ preventScroll: true });
  scheduleRenew();
}

/** For an `alternative` query: the hypothesis it names, in words and drawn. */
async function showHypothesis(q) {
  const box = $("q-hyp");
  box.hidden = q.kind !== QueryKind.ALTERNATIVE;
  if (box.hidden) return;
  $("q-hyp-words").textContent = "Loading the learner's understanding of the task…";
  $("q-hyp-graph").textContent = "";
  $("q-hyp-scroll").hidden = true;
  let h;
  try {
    const all = await api.get(`/api/jobs/${encodeURIComponent(job.id)}/hypotheses`);
    h = all.find((x) => x.id === q.hypothesis_id);
  } catch (err) {
    $("q-hyp-words").textContent = `Could not load the hypothesis: ${err.message}`;
    return;
  }
  if (query !== q) return;
  if (!h) { $("q-hyp-words").textContent = "The hypothesis this question names is gone."; return; }
  const d = h.description;
  $("q-hyp-words").textContent = d ? `The learner thinks: ${d.text}` : "The learner's hypothesis is drawn below.";
  let text;
  try {
    text = await api.text(`/api/jobs/${encodeURIComponent(job.id)}/hypotheses/${h.iteration}.svg`,
      { query: { direction: $("q-hyp").clientWidth < 520 ? "TB" : "LR" } });
  } catch { return; }
  if (query !== q) return;
  const svg = safeSvg(text);
  if (!svg) return;
  svg.setAttribute("role", "img");
  svg.setAttribute("aria-label", "The learner's hypothesis as a state diagram");
  svg.removeAttribute("width");
  svg.removeAttribute("height");
  const graph = $("q-hyp-graph");
  graph.append(svg);
  graph.dataset.layout = svg.getAttribute("data-layout") || "";
  fitDrawing(graph); // labels 12 px or more on screen: a big drawing scrolls
  $("q-hyp-scroll").hidden = graph.scrollWidth <= graph.clientWidth + 2;
}

/** After an answer the new question is in view (on a phone the buttons sit below it). */
function revealQuestion() {
  const r = $("question").getBoundingClientRect();
  if (r.top < 0 || r.top > window.innerHeight * 0.45) $("q-area").scrollIntoView({ block: "start" });
}

/** What giving fewer than the `n` demonstrations wanted costs. */
function fewerWords(n) {
  return `One is enough to answer. Each is an example the reward network learns the task from: with fewer than ${n}, ` +
    "it learns from fewer examples, so its policy may fall short and the learner ask more questions later.";
}

/** What the learner needs from this question, and why it asks. */
function showNeed(q) {
  const n = q.demonstrations_wanted;
  let need;
  if (q.kind === QueryKind.ALTERNATIVE) {
    need = "To show another way, record it on the map (one demonstration is enough); if there is none, say so.";
  } else if (q.kind === QueryKind.DEMONSTRATE) {
    need = `The learner needs ${n > 1 ? `${n} demonstrations` : "a demonstration"} of the task done${q.start ? `, best from row ${q.start[0]}, column ${q.start[1]} (marked on the map)` : ""}.`;
  } else if (n === 0) {
    need = "No demonstration needed: a yes or a no is the whole answer.";
  } else {
    need = `With a yes the learner needs ${n} demonstration${n > 1 ? "s" : ""} (from different start cells if you can); a no needs none.`;
  }
  $("q-need").textContent = need;
  const fewer = q.kind !== QueryKind.ALTERNATIVE && n > 1 ? fewerWords(n) : "";
  $("q-fewer").textContent = fewer;
  $("q-fewer").hidden = !fewer;
  showReason(q);
  $("q-purpose").textContent = purposeWords(q);
}

/** Why the question is asked (where a demonstration should start; why a word comes again). */
function showReason(q) {
  const reason = $("q-reason");
  reason.hidden = !q.reason || q.kind === QueryKind.ALTERNATIVE;
  reason.textContent = !q.reason ? ""
    : q.kind === QueryKind.DEMONSTRATE ? `Why there: ${q.reason}.`
      : q.kind === QueryKind.ALTERNATIVE ? "" : `Why it is asked again: ${plainWords(q.reason, q.kind)}.`;
  showRepeat(q);
}

/** A word asked again: which earlier answers are in doubt, and how many more times it may come. */
function showRepeat(q) {
  const box = $("q-repeat");
  const r = q.repeat;
  box.hidden = !r;
  box.textContent = "";
  if (!r) return;
  const kind = KINDS[q.kind];
  const said = (e) => `question ${e.seq}: “${e.accepted ? kind.yes.toLowerCase() : kind.no.toLowerCase()}”`;
  const earlier = r.earlier.length
    ? `Your earlier answer${r.earlier.length > 1 ? "s" : ""} to this word, the one${r.earlier.length > 1 ? "s" : ""} in doubt: ${r.earlier.map(said).join("; ")}.`
    : "No earlier answer to this word is in doubt: a demonstration went this way, and this asks whether that way completes the task.";
  const left = r.at_most_left;
  box.append(earlier, " ", `It asks this word at most ${left === 1 ? "this once more" : `${left} more times, this one included`}; ` +
    "it stops as soon as your answers agree enough.");
  box.dataset.left = String(left);
}

function showMeta() {
  if (!query) return;
  const until = expiresAt(query);
  $("q-meta").textContent = until ? `Reserved for you until ${until.toLocaleTimeString()}.` : "";
}

// -- input ---------------------------------------------------------------------------------------
function ready() {
  if (performance.now() >= armedAt) return true;
  setStatus("That came just as a new question appeared, so it was ignored: read the new question first.");
  return false;
}

/** Input handlers: nothing while no question is shown, or in the moment after a new one. */
function input(fn) {
  return (...args) => { if (query && ready()) fn(...args); };
}

function openRecord(open = true) {
  if (!query) return;
  recordOpen = open || wantsRecording(query);
  if (!recordOpen) { rec = { start: null, actions: [] }; saved = []; }
  render();
}

// -- recording -----------------------------------------------------------------------------------
function current() {
  return rec && rec.start ? replay(map, rec.start, rec.actions) : null;
}

function startAt(cell) {
  if (!query || busy) return;
  if (blocked(map, cell)) {
    cursor = cell;
    setStatus(`Row ${cell[0]}, column ${cell[1]} is a wall: the agent can't start there. Pick another cell.`);
    render();
    return;
  }
  recordOpen = true;
  reviewing = null;
  rec = { start: cell, actions: [] };
  cursor = cell;
  setError(null);
  setStatus("");
  const r = current();
  log(`Started at row ${cell[0]}, column ${cell[1]}.`);
  if (r.events[0] != null) announceEvent(r, 0);
  render();
}

function move(action) {
  if (!query || busy || !movesOf(map).includes(action)) return;
  recordOpen = true;
  if (!rec.start) {
    cursor = moveCursor(cursor, action);
    render();
    return;
  }
  rec.actions.push(action);
  reviewing = null;
  setError(null);
  const r = current();
  const t = r.states.length - 1;
  if (r.events[t] != null) announceEvent(r, t);
  render();
}

/** The start-cell mark moves over walls too (it only picks a cell; a wall is refused on start). */
function moveCursor(cell, action) { return step(map, cell, action, { walls: false }); }

function announceEvent(r, t) {
  const k = r.events[t];
  const produced = r.events.slice(0, t + 1).filter((e) => e != null);
  const where = t === 0 ? "At the start" : `Step ${t}`;
  let text = `${where}: entered ${regionName(k)}`;
  let cls = "ev";
  if (query.word) {
    const p = progress(query.word, produced);
    if (p.state === "off") { text += ` — off track: ${p.reason}.`; cls = "ev off"; }
    else text += ` — subgoal ${produced.length} of ${query.word.length}${p.state === "done" ? ", the word is complete" : ""}.`;
  } else {
    text += ` (region ${produced.length} of your path).`;
  }
  const item = el("li", { class: cls }, el("time", { text: new Date().toLocaleTimeString() }), " ", regionChip(k), " ", text);
  $("log").prepend(item);
}

function undo() {
  if (!query || busy || !rec.start) return;
  if (rec.actions.length) rec.actions.pop();
  else { cursor = rec.start; rec = { start: null, actions: [] }; }
  reviewing = null;
  setError(null);
  render();
}

function restart() {
  if (!query || busy) return;
  if (rec.start) cursor = rec.start;
  rec = { start: null, actions: [] };
  reviewing = null;
  setError(null);
  log("Restarted the demonstration.");
  render();
}

function wanted() { return query ? Math.max(query.demonstrations_wanted, 1) : 1; }

function keep() {
  if (!query || busy || !rec.start || saved.length + 1 >= wanted()) return;
  saved.push({ start: rec.start, actions: rec.actions.slice() });
  reviewing = null;
  log(`Kept demonstration ${saved.length}.`);
  cursor = rec.start;
  rec = { start: null, actions: [] };
  render();
}

function toggleRoute() {
  if (!route) return;
  recordOpen = true;
  showRoute = !showRoute;
  render();
}

// -- drawing the state ---------------------------------------------------------------------------
function render() {
  if (!view) return;
  const canvas = $("map");
  if (!query) {
    view.set({ path: null, agent: null, cursor: null, route: null, marks: [], errorCell: null, suggest: null });
    $("position").textContent = "";
    canvas.dataset.suggested = "";
    canvas.classList.remove("steer");
    return;
  }
  const r = current();
  const marks = [];
  if (r) {
    // the cells where subgoal events happened light up (red where the word was left)
    const produced0 = [];
    r.events.forEach((e, t) => {
      if (e == null) return;
      produced0.push(e);
      const off = query.word && progress(query.word, produced0).state === "off";
      marks.push({ cell: r.states[t], color: off ? "#dc2626" : "#ffffff" });
    });
  }
  const routeCells = showRoute && route ? replay(map, route.start, route.actions).states : null;
  const suggest = query.start || null;
  view.set({
    path: r ? r.states : null, agent: r ? r.states[r.states.length - 1] : null,
    cursor: r || !recordOpen ? null : cursor, route: routeCells, marks, suggest,
    errorCell: view.state.errorCell && r ? view.state.errorCell : null,
  });
  const at = r ? r.states[r.states.length - 1] : cursor;
  canvas.dataset.start = rec.start ? rec.start.join(",") : "";
  canvas.dataset.agent = r ? at.join(",") : "";
  canvas.dataset.cursor = r ? "" : cursor.join(",");
  canvas.dataset.steps = String(rec.actions.length);
  canvas.dataset.suggested = suggest ? suggest.join(",") : "";
  canvas.classList.toggle("steer", recordOpen);
  $("position").textContent = r
    ? `Agent at row ${at[0]}, column ${at[1]}, ${nearWords(map, at)} · ${rec.actions.length} step${rec.actions.length === 1 ? "" : "s"}`
    : recordOpen ? `Start cell: row ${at[0]}, column ${at[1]}, ${nearWords(map, at)}` : "";

  renderWord(r);
  renderTrack(r);
  renderRecording(r);
  $("btn-yes").disabled = busy || !KINDS[query.kind];
  $("btn-no").disabled = busy || !KINDS[query.kind] || !KINDS[query.kind].no;
  $("btn-unsure").disabled = busy;
  show("review", !!reviewing);
  $("answer-buttons").hidden = !!reviewing;
  $("btn-send").disabled = busy || !reviewing || reviewing.some((d) => !d.word.length);
  $("btn-redo").disabled = busy;
}

/** The word with each subgoal's state; for a free demonstration, the regions entered, neutrally. */
function renderWord(r) {
  const produced = r ? r.word : [];
  const p = progress(query.word, produced);
  const wordBox = $("q-word");
  wordBox.textContent = "";
  if (query.word) {
    const row = el("ol", { class: `word big${query.word.length > 8 ? " long" : ""}`, "aria-label": `The word, subgoal by subgoal: ${wordWords(query.word)}` });
    if (!query.word.length) row.append(el("li", { class: "empty-word", text: "ε — no subgoals at all (visit no region)" }));
    query.word.forEach((k, i) => {
      let state = "pending";
      if (i < produced.length) state = p.state === "off" && i >= p.at ? "wrong" : "done";
      else if (i === produced.length && p.state === "on" && r) state = "next";
      const chip = regionChip(k, state);
      chip.setAttribute("aria-label", `Subgoal ${i + 1}: ${regionName(k)}, ${state === "next" ? "next" : state}`);
      row.append(el("li", { class: `subgoal ${state}` }, el("span", { class: "idx", text: String(i + 1) }), chip));
    });
    wordBox.append(row);
    if (query.word.length) wordBox.append(el("p", { class: "word-words muted small", text: `In words: ${wordWords(query.word)}.` }));
  }
  if (produced.length && (!query.word || p.state === "off")) {
    // the page knows a membership word, so it can say where a path left it; for a free
    // demonstration it knows no task, so the regions entered are shown as they are
    const got = el("div", { class: "produced" }, el("span", { class: "muted small", text: query.word ? "Your path produced: " : "Regions entered so far: " }));
    produced.forEach((k, i) => {
      got.append(regionChip(k, !query.word ? "seen" : i >= p.at ? "wrong" : "done"));
    });
    wordBox.append(got);
  }
}

function renderTrack(r) {
  const produced = r ? r.word : [];
  const p = progress(query.word, produced);
  let text;
  let cls = "";
  if (!KINDS[query.kind]) {
    text = "";
  } else if (!recordOpen) {
    text = `Answer with the buttons below${touch() ? "" : " (Y or N)"}. Trying it on the map first is up to you.`;
  } else if (!r) {
    text = touch()
      ? `Tap the marked cell to start there, or tap another cell${query.start ? "" : " to start from"}.`
      : query.start
        ? "Start at the marked cell (Enter, or click it), or choose another: click a cell."
        : "Pick a start cell: click one, or press Enter to start at the marked cell (the arrow keys move the mark).";
  } else if (!query.word) {
    text = produced.length
      ? `${produced.length} region${produced.length > 1 ? "s" : ""} entered. Send it once you have done the task.`
      : "No region entered yet.";
    cls = "idle";
  } else if (p.state === "done") {
    text = "✓ The path realises the whole word. Does it complete the task?";
    cls = "done";
  } else if (p.state === "on") {
    const next = query.word[produced.length];
    text = `On track: ${produced.length} of ${query.word.length} subgoals; next ${regionName(next)}.`;
    cls = "on";
  } else {
    text = `✗ Off track: ${p.reason}. ${touch() ? "Undo, or Restart." : "Undo (U) or restart (R)."}`;
    cls = "off";
  }
  const track = $("track");
  track.className = `track ${cls}`.trim();
  if (track.textContent !== text) track.textContent = text;
}

function renderRecording(r) {
  const n = wanted();
  show("record-card", recordOpen);
  show("pad", recordOpen);
  show("pad-hint", recordOpen && coarse.matches);
  const rb = $("btn-record");
  rb.hidden = wantsRecording(query) || !KINDS[query.kind];
  rb.setAttribute("aria-expanded", String(recordOpen));
  rb.textContent = recordOpen ? "Hide the map controls" : "Try it on the map (optional)";
  const total = saved.length + (r ? 1 : 0);
  $("rec-count").textContent = !query.demonstrations_wanted ? `${total} recorded (optional)`
    : total >= n ? `${total} of ${n} wanted: all there`
      : total ? `${total} of ${n} wanted: ${n - total} more would help` : `0 of ${n} wanted: at least one needed`;
  const how = touch() ? "Move with the arrows under the map, or a swipe on it."
    : `Move with the arrow keys, W A S D${moves.length === 8 ? " (Q E Z C or the keypad's 7 9 1 3 for the diagonals)" : ""}, ` +
      "the arrows under the map, or a swipe on it.";
  $("rec-hint").textContent = r
    ? `${how} Each region you enter is marked on the map.${walled ? " Walls stop the agent." : ""}`
    : "Choose where the agent starts.";
  $("btn-start").disabled = !!r;
  $("btn-start").innerHTML = "";
  $("btn-start").append(query.start && !r ? "Start at the suggested cell" : "Start here", " ", el("kbd", { text: "Enter" }));
  $("btn-undo").disabled = !r;
  $("btn-restart").disabled = !r;
  $("btn-keep").hidden = n < 2;
  $("btn-keep").disabled = !r || saved.length + 1 >= n;
  const route_ = $("btn-route");
  route_.hidden = !route;
  route_.setAttribute("aria-pressed", String(showRoute));
  route_.innerHTML = "";
  route_.append(`${showRoute ? "Hide" : "Show"} a route `, el("kbd", { text: "H" }));
  const list = $("saved");
  list.textContent = "";
  saved.forEach((d, i) => {
    const rp = replay(map, d.start, d.actions);
    const ok = query.word ? progress(query.word, rp.word).state === "done" : true;
    list.append(el("li", { class: ok ? "ok" : "bad" },
      `Demonstration ${i + 1}: start (${d.start[0]}, ${d.start[1]}), ${d.actions.length} steps ${ok ? "" : "✗ does not realise the word"} `,
      el("button", { class: "btn small ghost", type: "button", "aria-label": `Discard demonstration ${i + 1}`,
        onclick: () => { saved.splice(i, 1); render(); } }, "Discard")));
  });
}

// -- answering -----------------------------------------------------------------------------------
async function answer(accepted, confirmed = false) {
  if (!query || busy || !KINDS[query.kind]) return;
  if (!accepted && !KINDS[query.kind].no) return;
  if (reviewing && !accepted) return; // "redo" is the way back from the review
  const demos = [];
  if (accepted) {
    demos.push(...saved);
    if (rec.start) demos.push({ start: rec.start, actions: rec.actions.slice() });
    if (!demos.length && (KINDS[query.kind].demonstration_required || query.demonstrations_wanted > 0)) {
      setError("record at least one demonstration first: pick a start cell and fly the agent through the subgoals.",
        "Not sent yet: ");
      recordOpen = true;
      render();
      return;
    }
    if (query.word && !shortOfWord(demos)) return;
    if (!query.word && !reviewing) { openReview(demos); return; }
  }
  reviewing = null;
  const body = { accepted, demonstrations: demos.map((d) => ({ start: [d.start[0], d.start[1]], actions: d.actions })) };
  if (confirmed) body.confirmed = true;
  busy = true;
  setError(null);
  setStatus("Sending…", true);
  render();
  try {
    await api.post(`/api/queries/${encodeURIComponent(query.id)}/answer`, body,
      { query: { demonstrator: demonstratorName(jobId) } });
    const kind = KINDS[query.kind];
    const what = query.kind === QueryKind.DEMONSTRATE ? "Demonstration sent"
      : query.kind === QueryKind.ALTERNATIVE ? (accepted ? "Another way sent" : `Answered “${kind.no}”`)
        : accepted ? `Answered “${kind.yes.toLowerCase()}”${demos.length ? ` with ${demos.length} demonstration${demos.length > 1 ? "s" : ""}` : ""}`
          : `Answered “${kind.no.toLowerCase()}”`;
    log(`${what}.`, "sent");
    remember(query, what);
    setStatus(`${what}. Thank you!`);
    busy = false;
    view.state.errorCell = null;
    nextQuery();
  } catch (err) {
    busy = false;
    if (err instanceof ApiError && err.code === Reason.CONFIRMATION_NEEDED) {
      // a yes to the empty word says the task needs nothing at all: the server wants it confirmed
      if (window.confirm("A yes to no subgoals at all says the task is complete before any region is " +
        "visited, so every sequence completes it. Is that really what you mean?")) {
        render();
        return answer(accepted, true);
      }
      setStatus("Not sent: answer again when you are sure.");
    } else if (err instanceof ApiError && err.status === 422) {
      showRejection(err, demos);
    } else if (err instanceof ApiError && err.status === 409) {
      setError(`${err.message}. Moving on to the next question.`);
      log(`The server closed this question: ${err.message}.`, "off");
      setStatus("");
      setTimeout(nextQuery, 1500);
    } else if (err instanceof ApiError && (err.status === 401 || err.status === 403)) {
      setError(`${err.message}: this link no longer opens the job.`);
      setStatus("");
    } else {
      setError(`could not send the answer (${err.message}). Try again.`);
      setStatus("");
    }
    render();
  }
}

/** This page's recent answers, each with "take back" while the job runs. */
function remember(q, what) {
  mine.unshift({ id: q.id, seq: q.seq, what, back: false });
  mine.length = Math.min(mine.length, MINE_SHOWN);
  drawMine();
}

function drawMine() {
  const ol = $("mine");
  ol.textContent = "";
  $("mine-card").hidden = !mine.length;
  for (const m of mine) {
    const li = el("li", { "data-query-id": m.id },
      el("span", { text: `Question ${m.seq}: ${m.what}${m.back ? " (taken back)" : ""}` }));
    if (!m.back) {
      li.append(el("button", { class: "btn small", type: "button", text: "Take back",
        "aria-label": `Take back your answer to question ${m.seq}`, onclick: () => takeBack(m) }));
    }
    ol.append(li);
  }
}

async function takeBack(m) {
  try {
    await api.post(`/api/queries/${encodeURIComponent(m.id)}/withdraw`, {});
    m.back = true;
    log(`You took back your answer to question ${m.seq}; the learner may ask it again.`, "sent");
    setStatus(`Your answer to question ${m.seq} is taken back.`);
    // the question on the page may be asked because of it: its reasons anew, once the server's
    // next step has taken the withdrawal in
    for (const ms of [0, 1500, 4000]) setTimeout(renew, ms);
  } catch (err) {
    setError(`could not take back the answer to question ${m.seq}: ${err.message}.`);
  }
  drawMine();
}

/** Deaf to input for a moment (a second tap meant for what was there before is lost), visibly. */
function arm() {
  const q = query;
  armedAt = performance.now() + GUARD_MS;
  const bar = $("answer-card");
  bar.classList.add("arming");
  setTimeout(() => { if (query === q && performance.now() >= armedAt) bar.classList.remove("arming"); }, GUARD_MS);
}

/** A membership answer's demonstrations checked on the page before sending: each must realise the
 * word; one that doesn't is named, with where it left the word or how far it got (false). */
function shortOfWord(demos) {
  for (let i = 0; i < demos.length; i++) {
    const d = demos[i];
    const rp = replay(map, d.start, d.actions);
    const p = progress(query.word, rp.word);
    if (p.state === "done") continue;
    const which = demos.length > 1 ? `Demonstration ${i + 1}` : "Your demonstration";
    let text;
    let t = rp.states.length - 1;
    if (p.state === "off") {
      text = `${which} ${p.reason}.`;
      let seen = 0;
      rp.events.forEach((e, s) => { if (e != null && seen++ === p.at) t = s; });
    } else {
      const next = query.word[rp.word.length];
      text = `${which} ends after ${rp.word.length} of the word's ${query.word.length} subgoals ` +
        `(next: ${regionName(next)}). Carry on to it, or undo.`;
    }
    setError(text, "Not sent yet: ");
    $("answer-error").dataset.step = String(t - 1);
    view.state.errorCell = rp.states[t];
    log(`Not sent: ${text}`, "off");
    render();
    return false;
  }
  return true;
}

/** A free or `alternative` demonstration shown back before it is sent: the regions it visited,
 * in order and by name, with "send" and "redo". */
function openReview(demos) {
  reviewing = demos.map((d) => ({ ...d, word: replay(map, d.start, d.actions).word }));
  setError(null);
  const box = $("review-list");
  box.textContent = "";
  reviewing.forEach((d, i) => {
    const head = reviewing.length > 1 ? `Demonstration ${i + 1}` : "Your demonstration";
    const item = el("li", { class: d.word.length ? "" : "bad", "data-word": d.word.join(",") });
    if (!d.word.length) {
      item.append(`${head} visits no region, so it completes nothing: redo it.`);
    } else {
      item.append(`${head} visits ${d.word.length} region${d.word.length > 1 ? "s" : ""}, in this order: `);
      const row = el("ol", { class: "word review-word", "aria-label": wordWords(d.word) });
      d.word.forEach((k, j) => row.append(el("li", { class: "subgoal" }, el("span", { class: "idx", text: String(j + 1) }), regionChip(k, "seen"))));
      item.append(row, el("span", { class: "muted small", text: `In words: ${wordWords(d.word)}.` }));
    }
    box.append(item);
  });
  $("btn-send").disabled = reviewing.some((d) => !d.word.length);
  arm(); // a double tap on "send the demonstration" is not a "send"
  log(`Check before sending: ${reviewing.map((d) => wordWords(d.word)).join("; ")}.`);
  render();
  $("review-title").focus({ preventScroll: true });
}

function closeReview() {
  if (!reviewing) return;
  reviewing = null;
  render();
}

function redo() {
  if (!query || busy) return;
  reviewing = null;
  saved = [];
  restart();
}

function showRejection(err, demos) {
  const detail = err.detail;
  setStatus("");
  if (err.code === Reason.ALREADY_ACCEPTED) {
    // an "another way?" answer showing a way the hypothesis already has: the whole walk is fine
    const d = demos[detail.demonstration];
    const way = d ? ` (${wordWords(replay(map, d.start, d.actions).word)})` : "";
    setError(`the learner already knows that way${way}: show a way it misses, ` +
      `or answer “${KINDS[QueryKind.ALTERNATIVE].no}”.`);
    log(`Not accepted: the learner already knows that way. Show another, or answer “${KINDS[QueryKind.ALTERNATIVE].no}”.`, "off");
  } else if (err.code === Reason.DEMONSTRATION_REFUSED) {
    const i = detail.demonstration;
    const d = demos[i];
    const stepText = detail.step >= 0 ? `step ${detail.step + 1}` : "the start cell";
    const label = demos.length > 1 ? `Demonstration ${i + 1}, ${stepText}` : `At ${stepText}`;
    setError(`${label}: ${plainWords(detail.reason, query.kind)}.`);
    $("answer-error").dataset.step = String(detail.step);
    if (d) {
      const rp = replay(map, d.start, d.actions);
      const cell = rp.states[Math.min(detail.step + 1, rp.states.length - 1)];
      view.state.errorCell = cell;
      if (i === saved.length) {
        log(`Not accepted: ${plainWords(detail.reason, query.kind)} (${stepText}). Undo or carry on, then answer again.`, "off");
      } else {
        log(`Not accepted: kept demonstration ${i + 1}: ${plainWords(detail.reason, query.kind)}. Discard it and answer again.`, "off");
      }
    }
  } else {
    const text = plainWords(describeDetail(detail), query.kind) || "the server did not accept this answer";
    setError(text);
    log(`Not accepted: ${text}`, "off");
  }
}

// -- wiring --------------------------------------------------------------------------------------
function tapCell(cell) {
  if (!cell) return;
  if (!rec.start || !rec.actions.length) { startAt(cell); return; }
  // a stray tap must not throw a recording away: restarting elsewhere takes Restart first
  setStatus("Tap Restart first to start again from another cell.");
}

function wireTouch(canvas) {
  let touch = null; // {id, x, y, x0, y0, moved}
  canvas.addEventListener("pointerdown", (ev) => {
    if (ev.pointerType === "mouse") return;
    touch = { id: ev.pointerId, x: ev.clientX, y: ev.clientY, x0: ev.clientX, y0: ev.clientY, moved: false };
  });
  canvas.addEventListener("pointermove", (ev) => {
    if (!touch || ev.pointerId !== touch.id || !recordOpen) return;
    const dx = ev.clientX - touch.x, dy = ev.clientY - touch.y;
    // one step per cell's length of swipe, so a long swipe moves several cells
    const stride = Math.max(24, view.cell * 0.9);
    if (Math.max(Math.abs(dx), Math.abs(dy)) < stride) return;
    const action = swipeMove(dx, dy);
    touch.x = ev.clientX;
    touch.y = ev.clientY;
    touch.moved = true;
    input(move)(action);
  });
  const end = (ev) => {
    if (!touch || ev.pointerId !== touch.id) return;
    const tap = !touch.moved && Math.hypot(ev.clientX - touch.x0, ev.clientY - touch.y0) < 12;
    touch = null;
    if (tap && ev.type === "pointerup") input(tapCell)(view.cellAt(ev));
  };
  canvas.addEventListener("pointerup", end);
  canvas.addEventListener("pointercancel", end);
}

/** A swipe's move: the nearest of the world's directions (a diagonal within 22.5 degrees of one). */
function swipeMove(dx, dy) {
  const ax = Math.abs(dx), ay = Math.abs(dy);
  const v = dy > 0 ? "down" : "up", h = dx > 0 ? "right" : "left";
  if (moves.length === 8 && Math.min(ax, ay) > Math.tan(Math.PI / 8) * Math.max(ax, ay)) return `${v}-${h}`;
  return ax > ay ? h : v;
}

/** Room under the page for the fixed answer bar, however tall it grows. */
function keepBarClear() {
  const bar = $("answer-card");
  const fit = () => { document.body.style.paddingBottom = `${bar.hidden ? 0 : bar.offsetHeight + 16}px`; };
  new ResizeObserver(fit).observe(bar);
  new MutationObserver(fit).observe(bar, { attributes: true, attributeFilter: ["hidden"] });
  fit();
}

function wire() {
  $("btn-start").onclick = input(() => startAt(cursor));
  $("btn-undo").onclick = input(undo);
  $("btn-restart").onclick = input(restart);
  $("btn-keep").onclick = input(keep);
  $("btn-route").onclick = input(toggleRoute);
  $("btn-record").onclick = input(() => openRecord(!recordOpen));
  $("btn-yes").onclick = input(() => answer(true));
  $("btn-no").onclick = input(() => answer(false));
  $("btn-send").onclick = input(() => answer(true));
  $("btn-unsure").onclick = input(unsure);
  $("btn-redo").onclick = input(redo);
  $("btn-back").onclick = input(closeReview);
  for (const b of document.querySelectorAll("[data-move]")) {
    // a finger moves on touch down: quick taps on one arrow are steps, never a double tap
    // (the browser may fold a second quick tap into a gesture and send no click for it)
    b.addEventListener("pointerdown", (ev) => {
      if (ev.pointerType === "mouse") return;
      ev.preventDefault();
      input(() => move(b.dataset.move))();
    });
    b.addEventListener("click", (ev) => {
      if (ev.pointerType === "touch" || ev.pointerType === "pen") return; // moved on pointerdown
      input(() => move(b.dataset.move))();
    });
  }
  const canvas = $("map");
  canvas.addEventListener("click", (ev) => {
    if (ev.pointerType && ev.pointerType !== "mouse") return; // touch taps: see wireTouch
    input(() => {
      const cell = view.cellAt(ev);
      if (!cell) return;
      if (rec.start && rec.actions.length) log("Restarted from the clicked cell.");
      startAt(cell);
    })();
  });
  wireTouch(canvas);
  document.addEventListener("keydown", onKey);
  document.addEventListener("visibilitychange", () => {
    if (document.visibilityState === "hidden") onHidden(); else onVisible();
  });
  window.addEventListener("pagehide", onHidden);
  window.addEventListener("pageshow", (ev) => { if (ev.persisted) onVisible(); });
}

function onKey(ev) {
  if (ev.ctrlKey || ev.metaKey || ev.altKey) return;
  const t = ev.target;
  const tag = t && t.tagName;
  if (tag === "INPUT" || tag === "TEXTAREA" || tag === "SELECT" || (t && t.isContentEditable)) return;
  const onControl = tag === "BUTTON" || tag === "A" || tag === "SUMMARY";
  if (!query) return;
  const key = ev.key;
  const mv = PADMOVES[ev.code] || KEYMOVES[key];
  const movesKey = mv && moves.includes(mv);
  if (mv && !movesKey) return; // a diagonal in a 4-move world: not a key of this page
  const known = movesKey || ((key === "Enter" || key === " ") && !onControl) ||
    ["u", "backspace", "r", "k", "h", "y", "n"].includes(key.toLowerCase());
  if (!known) return;
  ev.preventDefault();
  if (!ready()) return;
  if (movesKey) { move(mv); return; }
  if (key === "Enter" || key === " ") { if (!rec.start) startAt(cursor); return; }
  switch (key.toLowerCase()) {
    case "u": case "backspace": undo(); break;
    case "r": if (reviewing) redo(); else restart(); break;
    case "k": keep(); break;
    case "h": toggleRoute(); break;
    case "y": answer(true); break;
    case "n": answer(false); break;
    default: break;
  }
}

main();
