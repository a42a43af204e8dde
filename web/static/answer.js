// The demonstrator's page: lease a question, fly the agent through the subgoals, answer.
import { Api, ApiError, adminToken, demonstratorName, describeDetail, el, tokenFromFragment } from "./api.js";
import {
  MapView, centralFreeCell, legend, planRoute, progress, regionChip, regionName, replay, step,
} from "./map.js";

const $ = (id) => document.getElementById(id);
const jobId = decodeURIComponent(location.pathname.replace(/\/+$/, "").split("/").pop());
const tokenKey = `atig.token.${jobId}`;
const FINISHED = ["succeeded", "failed", "cancelled"];
const KEYMOVES = {
  ArrowUp: "up", ArrowDown: "down", ArrowLeft: "left", ArrowRight: "right",
  w: "up", s: "down", a: "left", d: "right", W: "up", S: "down", A: "left", D: "right",
};

let api = null;
let map = null;
let view = null;
let query = null;        // the leased question
let rec = null;          // {start, actions} being recorded
let cursor = null;       // start-cell cursor before the recording starts
let saved = [];          // kept demonstrations (when several are wanted)
let route = null;        // a planned route for the word
let showRoute = false;
let busy = false;
let leaseLoop = 0;

function show(id, on) { $(id).hidden = !on; }

function log(text, cls = "") {
  const item = el("li", { class: cls }, el("time", { text: new Date().toLocaleTimeString() }), " ", text);
  const list = $("log");
  list.prepend(item);
  while (list.children.length > 40) list.lastChild.remove();
}

function setError(msg) {
  const box = $("answer-error");
  box.textContent = "";
  if (!msg) {
    box.hidden = true;
    if (view) view.state.errorCell = null;
    return;
  }
  box.hidden = false;
  box.append(el("strong", { text: "Not accepted: " }), msg);
}

function setStatus(msg, pending = false) {
  const box = $("answer-status");
  box.textContent = msg || "";
  box.classList.toggle("pending", pending);
}

// -- start ---------------------------------------------------------------------------------------
async function main() {
  $("legend-slot").append(legend());
  const fromLink = tokenFromFragment();
  if (fromLink) sessionStorage.setItem(tokenKey, fromLink);
  const token = fromLink || sessionStorage.getItem(tokenKey) || adminToken.get();
  if (!token) { askToken(); return; }
  await begin(token);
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

async function begin(token) {
  api = new Api(token);
  let job;
  try {
    job = await api.get(`/api/jobs/${encodeURIComponent(jobId)}`);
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
  view = new MapView($("map"), map, { maxCell: 44 });
  $("map").setAttribute("aria-label", `Grid map, ${map.height} rows by ${map.width} columns. ` +
    "Use the arrow keys or W A S D to move the agent; click a cell to start there.");
  wire();
  nextQuery();
}

function showJob(job) {
  const info = $("job-info");
  info.textContent = "";
  info.append(el("span", { class: "muted", text: "Job " }), el("code", { text: job.id }),
    el("span", { class: `badge status-${job.status}`, text: job.status }),
    el("span", { class: "muted small", text: `${job.questions_answered} answered` }));
}

function showWaiting(title, text) {
  show("waiting-card", true);
  show("question", false);
  show("record-card", false);
  show("answer-card", false);
  $("waiting-title").textContent = title;
  $("waiting-text").textContent = text;
}

// -- leasing -------------------------------------------------------------------------------------
async function nextQuery() {
  const mine = ++leaseLoop;
  query = null;
  render();
  showWaiting("Waiting for the next question…",
    "The server is working (asking, or training the reward network). The next question appears here by itself.");
  const name = demonstratorName();
  api.get(`/api/jobs/${encodeURIComponent(jobId)}`).then(showJob, () => {});
  let failures = 0;
  while (mine === leaseLoop) {
    try {
      const got = await api.post(`/api/jobs/${encodeURIComponent(jobId)}/queries/lease`, undefined,
        { query: { wait: 20, demonstrator: name } });
      failures = 0;
      if (got) { if (mine === leaseLoop) present(got); return; }
      const job = await api.get(`/api/jobs/${encodeURIComponent(jobId)}`);
      showJob(job);
      if (FINISHED.includes(job.status)) {
        showWaiting(`The job has ${job.status}`,
          job.status === "succeeded" ? "Thank you: there is nothing more to answer." : (job.error || job.phase));
        log(`The job ${job.status}.`);
        return;
      }
      $("waiting-text").textContent = `The job is ${job.status}: ${job.phase}.`;
    } catch (err) {
      failures++;
      $("waiting-text").textContent = `Lost the connection (${err.message}); trying again…`;
      await new Promise((r) => setTimeout(r, Math.min(1000 * 2 ** failures, 15000)));
    }
  }
}

function present(q) {
  query = q;
  saved = [];
  rec = { start: null, actions: [] };
  route = q.word ? planRoute(map, q.word) : null;
  cursor = route ? route.start : centralFreeCell(map);
  showRoute = false;
  setError(null);
  show("waiting-card", false);
  show("question", true);
  show("record-card", true);
  show("answer-card", true);
  const box = $("question");
  box.dataset.queryId = q.id;
  box.dataset.kind = q.kind;
  box.dataset.word = q.word ? q.word.join(",") : "";
  const free = q.kind === "demonstrate";
  $("q-kind").textContent = free ? "free demonstration" : q.kind === "confirm" ? "confirmation" : "membership";
  $("q-text").textContent = free
    ? "Show the task done, any way you like: pick a start cell and fly the agent through the subgoals."
    : "Does visiting these regions, in this order, complete the task? Fly the agent through them to try it.";
  const reason = $("q-reason");
  reason.hidden = !q.reason;
  reason.textContent = !q.reason ? "" : free ? `Hint: ${q.reason}.` : `Why this is asked again: ${q.reason}`;
  const n = q.demonstrations_wanted;
  const until = q.lease_expires_at ? new Date(/[zZ]|[+-]\d\d:?\d\d$/.test(q.lease_expires_at) ? q.lease_expires_at : `${q.lease_expires_at}Z`) : null;
  $("q-meta").textContent = [
    n === 0 ? "No demonstration needed: a yes or a no is the whole answer (you may still record one)."
      : `${n} demonstration${n > 1 ? "s" : ""} wanted${n > 1 ? " (from different start cells if you can; at least one)" : ""}.`,
    until && !isNaN(until) ? `Reserved for you until ${until.toLocaleTimeString()}.` : "",
    q.purpose ? `Purpose: ${q.purpose}.` : "",
  ].filter(Boolean).join(" ");
  $("btn-yes").innerHTML = free ? "Send the demonstration <kbd>Y</kbd>" : "Completes the task <kbd>Y</kbd>";
  $("btn-no").hidden = free;
  log(free ? "New question: show the task done." : `New question: ${q.word.length ? q.word.map(regionName).join(" → ") : "no subgoals"}.`, "q");
  render();
  $("map").focus({ preventScroll: true });
}

// -- recording -----------------------------------------------------------------------------------
function current() {
  return rec && rec.start ? replay(map, rec.start, rec.actions) : null;
}

function startAt(cell) {
  if (!query || busy) return;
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
  if (!query || busy) return;
  if (!rec.start) {
    cursor = step(map, cursor, action);
    render();
    return;
  }
  rec.actions.push(action);
  setError(null);
  const r = current();
  const t = r.states.length - 1;
  if (r.events[t] != null) announceEvent(r, t);
  render();
}

function announceEvent(r, t) {
  const k = r.events[t];
  const produced = r.events.slice(0, t + 1).filter((e) => e != null);
  const p = progress(query.word, produced);
  const where = t === 0 ? "At the start" : `Step ${t}`;
  let text = `${where}: entered ${regionName(k)}`;
  let cls = "ev";
  if (query.word) {
    if (p.state === "off") { text += ` — off track: ${p.reason}.`; cls = "ev off"; }
    else text += ` — subgoal ${produced.length} of ${query.word.length}${p.state === "done" ? ", the word is complete" : ""}.`;
  } else {
    text += ` (subgoal ${produced.length}).`;
  }
  const item = el("li", { class: cls }, el("time", { text: new Date().toLocaleTimeString() }), " ", regionChip(k), " ", text);
  $("log").prepend(item);
}

function undo() {
  if (!query || busy || !rec.start) return;
  if (rec.actions.length) rec.actions.pop();
  else { cursor = rec.start; rec = { start: null, actions: [] }; }
  setError(null);
  render();
}

function restart() {
  if (!query || busy) return;
  if (rec.start) cursor = rec.start;
  rec = { start: null, actions: [] };
  setError(null);
  log("Restarted the demonstration.");
  render();
}

function wanted() { return query ? Math.max(query.demonstrations_wanted, 1) : 1; }

function keep() {
  if (!query || busy || !rec.start || saved.length + 1 >= wanted()) return;
  saved.push({ start: rec.start, actions: rec.actions.slice() });
  log(`Kept demonstration ${saved.length}.`);
  cursor = rec.start;
  rec = { start: null, actions: [] };
  render();
}

function toggleRoute() {
  if (!route) return;
  showRoute = !showRoute;
  render();
}

// -- drawing the state ---------------------------------------------------------------------------
function render() {
  if (!view) return;
  const r = current();
  const marks = [];
  if (!query) {
    view.set({ path: null, agent: null, cursor: null, route: null, marks, errorCell: null });
    $("position").textContent = "";
    return;
  }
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
  view.set({
    path: r ? r.states : null, agent: r ? r.states[r.states.length - 1] : null,
    cursor: r ? null : cursor, route: routeCells, marks, errorCell: view.state.errorCell && r ? view.state.errorCell : null,
  });
  const at = r ? r.states[r.states.length - 1] : cursor;
  const canvas = $("map");
  canvas.dataset.start = rec.start ? rec.start.join(",") : "";
  canvas.dataset.agent = r ? at.join(",") : "";
  canvas.dataset.cursor = r ? "" : cursor.join(",");
  canvas.dataset.steps = String(rec.actions.length);
  $("position").textContent = r
    ? `Agent at row ${at[0]}, column ${at[1]} · ${rec.actions.length} step${rec.actions.length === 1 ? "" : "s"}`
    : `Start cell: row ${at[0]}, column ${at[1]}`;

  // the word with each subgoal's state
  const produced = r ? r.word : [];
  const p = progress(query.word, produced);
  const wordBox = $("q-word");
  wordBox.textContent = "";
  if (query.word) {
    const row = el("ol", { class: "word big", "aria-label": "The word, subgoal by subgoal" });
    if (!query.word.length) row.append(el("li", { class: "empty-word", text: "ε — no subgoals at all (visit no region)" }));
    query.word.forEach((k, i) => {
      let state = "pending";
      if (i < produced.length) state = p.state === "off" && i >= p.at ? "wrong" : "done";
      else if (i === produced.length && p.state === "on") state = "next";
      const chip = regionChip(k, state);
      chip.setAttribute("aria-label", `Subgoal ${i + 1}: ${regionName(k)}, ${state === "next" ? "next" : state}`);
      row.append(el("li", { class: `subgoal ${state}` }, el("span", { class: "idx", text: String(i + 1) }), chip));
    });
    wordBox.append(row);
  }
  if (produced.length && (!query.word || p.state === "off")) {
    const got = el("div", { class: "produced" }, el("span", { class: "muted small", text: "Your path produced: " }));
    produced.forEach((k, i) => {
      got.append(regionChip(k, query.word && i >= p.at ? "wrong" : "done"));
    });
    wordBox.append(got);
  }

  let text;
  let cls = "";
  if (!r) {
    text = "Pick a start cell: click one, or press Enter to start at the marked cell (the arrow keys move the mark).";
  } else if (!query.word) {
    text = produced.length
      ? `${produced.length} subgoal${produced.length > 1 ? "s" : ""} visited. Send it when the task is done.`
      : "No subgoal visited yet.";
    cls = produced.length ? "on" : "idle";
  } else if (p.state === "done") {
    text = "✓ The path realises the whole word. Does it complete the task?";
    cls = "done";
  } else if (p.state === "on") {
    const next = query.word[produced.length];
    text = `On track: ${produced.length} of ${query.word.length} subgoals; next ${regionName(next)}.`;
    cls = "on";
  } else {
    text = `✗ Off track: ${p.reason}. Undo (U) or restart (R).`;
    cls = "off";
  }

  const track = $("track");
  track.className = `track ${cls}`.trim();
  if (track.textContent !== text) track.textContent = text;

  // the recording controls
  const n = wanted();
  const total = saved.length + (r ? 1 : 0);
  $("rec-count").textContent = `${total} of ${n} wanted`;
  $("rec-hint").textContent = r
    ? "Move with the arrow keys or W A S D. Each region you enter lights up above."
    : "Choose where the agent starts.";
  $("btn-start").disabled = !!r;
  $("btn-undo").disabled = !r;
  $("btn-restart").disabled = !r;
  $("btn-keep").hidden = n < 2;
  $("btn-keep").disabled = !r || saved.length + 1 >= n;
  const rb = $("btn-route");
  rb.hidden = !route;
  rb.setAttribute("aria-pressed", String(showRoute));
  rb.innerHTML = `${showRoute ? "Hide" : "Show"} a route <kbd>H</kbd>`;
  const list = $("saved");
  list.textContent = "";
  saved.forEach((d, i) => {
    const rp = replay(map, d.start, d.actions);
    const ok = query.word ? progress(query.word, rp.word).state === "done" : true;
    list.append(el("li", { class: ok ? "ok" : "bad" },
      `Demonstration ${i + 1}: start (${d.start[0]}, ${d.start[1]}), ${d.actions.length} steps ${ok ? "✓" : "✗ does not realise the word"} `,
      el("button", { class: "btn small ghost", type: "button", "aria-label": `Discard demonstration ${i + 1}`,
        onclick: () => { saved.splice(i, 1); render(); } }, "Discard")));
  });
  $("btn-yes").disabled = busy;
  $("btn-no").disabled = busy;
}

// -- answering -----------------------------------------------------------------------------------
async function answer(accepted, confirmed = false) {
  if (!query || busy) return;
  if (!accepted && query.kind === "demonstrate") return;
  const demos = [];
  if (accepted) {
    demos.push(...saved);
    if (rec.start) demos.push({ start: rec.start, actions: rec.actions.slice() });
    if (!demos.length && (query.kind === "demonstrate" || query.demonstrations_wanted > 0)) {
      setError("record at least one demonstration first: pick a start cell and fly the agent through the subgoals.");
      return;
    }
  }
  const body = { accepted, demonstrations: demos.map((d) => ({ start: [d.start[0], d.start[1]], actions: d.actions })) };
  if (confirmed) body.confirmed = true;
  busy = true;
  setError(null);
  setStatus("Sending…", true);
  render();
  try {
    await api.post(`/api/queries/${encodeURIComponent(query.id)}/answer`, body,
      { query: { demonstrator: demonstratorName() } });
    const what = query.kind === "demonstrate" ? "Demonstration sent"
      : accepted ? `Answered “completes the task”${demos.length ? ` with ${demos.length} demonstration${demos.length > 1 ? "s" : ""}` : ""}`
        : "Answered “does not complete the task”";
    log(`${what}.`, "sent");
    setStatus(`${what}. Thank you!`);
    busy = false;
    view.state.errorCell = null;
    nextQuery();
  } catch (err) {
    busy = false;
    if (err instanceof ApiError && err.status === 422 && err.detail && err.detail.reason === "confirmation needed") {
      // a yes to the empty word says the task needs nothing at all: the server wants it confirmed
      if (window.confirm(`${err.detail.message.split("; if that")[0]}. Is that really what you mean?`)) {
        render();
        return answer(accepted, true);
      }
      setStatus("Not sent: answer again when you are sure.");
    } else if (err instanceof ApiError && err.status === 422) {
      showRejection(err.detail, demos);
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

function showRejection(detail, demos) {
  setStatus("");
  if (detail && typeof detail === "object" && !Array.isArray(detail) && "demonstration" in detail) {
    const i = detail.demonstration;
    const d = demos[i];
    const stepText = detail.step >= 0 ? `step ${detail.step + 1}` : "the start cell";
    const label = demos.length > 1 ? `Demonstration ${i + 1}, ${stepText}` : `At ${stepText}`;
    setError(`${label}: ${detail.reason}.`);
    $("answer-error").dataset.step = String(detail.step);
    if (d) {
      const rp = replay(map, d.start, d.actions);
      const cell = rp.states[Math.min(detail.step + 1, rp.states.length - 1)];
      view.state.errorCell = cell;
      if (i === saved.length) {
        log(`Not accepted: ${detail.reason} (${stepText}). Undo or carry on, then answer again.`, "off");
      } else {
        log(`Not accepted: kept demonstration ${i + 1}: ${detail.reason}. Discard it and answer again.`, "off");
      }
    }
  } else {
    setError(describeDetail(detail) || "the server did not accept this answer");
    log(`Not accepted: ${describeDetail(detail)}`, "off");
  }
}

// -- input ---------------------------------------------------------------------------------------
function wire() {
  $("btn-start").onclick = () => startAt(cursor);
  $("btn-undo").onclick = undo;
  $("btn-restart").onclick = restart;
  $("btn-keep").onclick = keep;
  $("btn-route").onclick = toggleRoute;
  $("btn-yes").onclick = () => answer(true);
  $("btn-no").onclick = () => answer(false);
  $("map").addEventListener("click", (ev) => {
    const cell = view.cellAt(ev);
    if (!cell || !query) return;
    if (rec.start && rec.actions.length) log("Restarted from the clicked cell.");
    startAt(cell);
  });
  document.addEventListener("keydown", onKey);
}

function onKey(ev) {
  if (ev.ctrlKey || ev.metaKey || ev.altKey) return;
  const t = ev.target;
  const tag = t && t.tagName;
  if (tag === "INPUT" || tag === "TEXTAREA" || tag === "SELECT" || (t && t.isContentEditable)) return;
  const onControl = tag === "BUTTON" || tag === "A" || tag === "SUMMARY";
  if (!query) return;
  const key = ev.key;
  if (KEYMOVES[key]) {
    ev.preventDefault();
    move(KEYMOVES[key]);
    return;
  }
  if ((key === "Enter" || key === " ") && !onControl) {
    ev.preventDefault();
    if (!rec.start) startAt(cursor);
    return;
  }
  switch (key.toLowerCase()) {
    case "u": case "backspace": ev.preventDefault(); undo(); break;
    case "r": ev.preventDefault(); restart(); break;
    case "k": ev.preventDefault(); keep(); break;
    case "h": ev.preventDefault(); toggleRoute(); break;
    case "y": ev.preventDefault(); answer(true); break;
    case "n": ev.preventDefault(); answer(false); break;
    default: break;
  }
}

main();
