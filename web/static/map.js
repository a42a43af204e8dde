// The grid world in the browser: colours, drawing on a canvas, the subgoal-event rule, replay
// and a shortest-route search (the same rules as server/learning/world.py and planner.py).

export const OBJECTS = ["building", "grass", "tree", "rock", "barrel", "tile"];
export const ACTIONS = ["up", "down", "left", "right"];
export const DELTAS = { up: [-1, 0], down: [1, 0], left: [0, -1], right: [0, 1] };

/** Region types: R0 building, R1 tree, R2 barrel, R3 rock; one colour each on every page. */
export const REGIONS = [
  { key: "R0", name: "building", object: 0, color: "#7c5cd6", tint: "#ddd3f5" },
  { key: "R1", name: "tree", object: 2, color: "#13875f", tint: "#bfe3cf" },
  { key: "R2", name: "barrel", object: 4, color: "#d9780b", tint: "#f7dcb6" },
  { key: "R3", name: "rock", object: 3, color: "#2f6db5", tint: "#c9d9ec" },
];
const OBJECT_FILL = ["#e6e0f6", "#eef4e6", "#d6ecdc", "#dde6f1", "#f8ead4", "#f2efe9"];
const OBJECT_MARK = ["#9d89d9", null, "#3f9b72", "#6a8fbc", "#d89a4a", "#cfc7b8"];

export function regionName(k) {
  const r = REGIONS[k];
  return r ? `${r.key} ${r.name}` : `symbol ${k}`;
}

/** A coloured chip for one region type (the word's symbols, legends, counterexamples). */
export function regionChip(k, extraClass = "") {
  const r = REGIONS[k];
  const chip = document.createElement("span");
  chip.className = `chip region-${k} ${extraClass}`.trim();
  chip.style.setProperty("--region", r ? r.color : "#666");
  chip.innerHTML = `<span class="chip-key">${r ? r.key : "?"}</span><span class="chip-name">${r ? r.name : k}</span>`;
  chip.title = regionName(k);
  return chip;
}

/** A word as chips; an empty word reads "(no subgoals)". */
export function wordChips(word, cls = "word") {
  const box = document.createElement("span");
  box.className = cls;
  if (!word || !word.length) {
    const e = document.createElement("span");
    e.className = "empty-word";
    e.textContent = "ε (no subgoals)";
    box.append(e);
  } else {
    word.forEach((k, i) => {
      if (i) {
        const arrow = document.createElement("span");
        arrow.className = "arrow";
        arrow.setAttribute("aria-hidden", "true");
        arrow.textContent = "→";
        box.append(arrow);
      }
      box.append(regionChip(k));
    });
  }
  box.setAttribute("aria-label", word && word.length ? word.map(regionName).join(", then ") : "no subgoals");
  return box;
}

/** The legend of region types (and what a region centre looks like). */
export function legend() {
  const box = document.createElement("div");
  box.className = "legend";
  box.setAttribute("aria-label", "Region types");
  for (let k = 0; k < REGIONS.length; k++) {
    const item = document.createElement("span");
    item.className = "legend-item";
    const sw = document.createElement("span");
    sw.className = "swatch";
    sw.style.background = REGIONS[k].color;
    item.append(sw, `${REGIONS[k].key} ${REGIONS[k].name}`);
    box.append(item);
  }
  return box;
}

// -- rules ---------------------------------------------------------------------------------------
export function labelAt(map, cell) { return map.labels[cell[0]][cell[1]]; }

/** The event of entering `cur` from `prev` (prev=null at t=0), or null. */
export function emits(map, prev, cur) {
  const k = labelAt(map, cur);
  if (k == null) return null;
  if (prev && labelAt(map, prev) === k) return null;
  return k;
}

export function step(map, cell, action) {
  const [dr, dc] = DELTAS[action];
  const r = cell[0] + dr;
  const c = cell[1] + dc;
  if (r < 0 || c < 0 || r >= map.height || c >= map.width) return cell;
  return [r, c];
}

/** Replay a demonstration: states, the event word, and each state's event (null where none). */
export function replay(map, start, actions) {
  const states = [start];
  const events = [emits(map, null, start)];
  let cur = start;
  for (const a of actions) {
    const nxt = step(map, cur, a);
    events.push(emits(map, cur, nxt));
    states.push(nxt);
    cur = nxt;
  }
  const word = events.filter((e) => e != null);
  return { states, events, word };
}

/**
 * How a produced word stands against the query's word: "done" (exactly the word), "on track"
 * (a proper prefix), or "off track" with the position it left the word.
 */
export function progress(target, produced) {
  if (target == null) return { state: produced.length ? "free" : "empty", at: produced.length };
  for (let i = 0; i < produced.length; i++) {
    if (i >= target.length) return { state: "off", at: i, reason: `entered ${regionName(produced[i])} after the word was complete` };
    if (produced[i] !== target[i]) {
      return { state: "off", at: i, reason: `entered ${regionName(produced[i])} where the word expects ${regionName(target[i])}` };
    }
  }
  if (produced.length === target.length) return { state: "done", at: produced.length };
  return { state: "on", at: produced.length };
}

/**
 * A shortest (start, actions) whose event word is exactly `word` (breadth-first over
 * (cell, subgoals done), from every start cell or the given one); null when there is none.
 */
export function planRoute(map, word, start = null) {
  const H = map.height, W = map.width, n = word.length, N = H * W;
  const size = N * (n + 1);
  const prev = new Int32Array(size).fill(-2);
  const act = new Int8Array(size).fill(-1);
  const queue = new Int32Array(size);
  let head = 0, tail = 0;
  const label = (i) => map.labels[Math.floor(i / W)][i % W];
  const starts = start ? [start[0] * W + start[1]] : Array.from({ length: N }, (_, i) => i);
  for (const s of starts) {
    const k = label(s);
    let p;
    if (k == null) p = 0;
    else if (n && word[0] === k) p = 1;
    else continue;
    const z = p * N + s;
    if (prev[z] !== -2) continue;
    prev[z] = -1;
    queue[tail++] = z;
  }
  while (head < tail) {
    const z = queue[head++];
    const p = Math.floor(z / N), i = z % N;
    if (p === n) {
      const actions = [];
      let cur = z;
      while (prev[cur] >= 0) { actions.push(ACTIONS[act[cur]]); cur = prev[cur]; }
      actions.reverse();
      const s = cur % N;
      return { start: [Math.floor(s / W), s % W], actions };
    }
    const r = Math.floor(i / W), c = i % W;
    for (let a = 0; a < 4; a++) {
      const [dr, dc] = DELTAS[ACTIONS[a]];
      const r2 = r + dr, c2 = c + dc;
      if (r2 < 0 || c2 < 0 || r2 >= H || c2 >= W) continue;
      const j = r2 * W + c2;
      const k = label(j);
      let p2 = p;
      if (k != null && k !== label(i)) {
        if (p < n && word[p] === k) p2 = p + 1;
        else continue;
      }
      const z2 = p2 * N + j;
      if (prev[z2] !== -2) continue;
      prev[z2] = z;
      act[z2] = a;
      queue[tail++] = z2;
    }
  }
  return null;
}

/** An unlabelled cell near the middle of the map (a start for a free demonstration). */
export function centralFreeCell(map) {
  const cr = (map.height - 1) / 2, cc = (map.width - 1) / 2;
  let best = [0, 0], bd = Infinity;
  for (let r = 0; r < map.height; r++) {
    for (let c = 0; c < map.width; c++) {
      if (map.labels[r][c] != null) continue;
      const d = Math.abs(r - cr) + Math.abs(c - cc);
      if (d < bd) { bd = d; best = [r, c]; }
    }
  }
  return best;
}

// -- drawing -------------------------------------------------------------------------------------
/**
 * A canvas view of a map. `state` holds what to draw over it: {path: [[r,c]...], agent: [r,c],
 * cursor: [r,c], route: [[r,c]...], marks: [{cell, color}], errorCell, suggest: [r,c] (a start
 * cell the learner suggests, ringed in amber)}.
 */
export class MapView {
  /** `fitHeight` (optional): the most pixels the map may take in height (the screen's room). */
  constructor(canvas, map, { maxCell = 40, minCell = 6, fitHeight = null } = {}) {
    this.canvas = canvas;
    this.map = map;
    this.maxCell = maxCell;
    this.minCell = minCell;
    this.fitHeight = fitHeight;
    this.state = {};
    this.resize = this.resize.bind(this);
    this.observer = new ResizeObserver(this.resize);
    this.observer.observe(canvas.parentElement);
    if (fitHeight) window.addEventListener("resize", this.resize);
    this.resize();
  }

  destroy() {
    this.observer.disconnect();
    window.removeEventListener("resize", this.resize);
  }

  resize() {
    const box = this.canvas.parentElement.getBoundingClientRect();
    const avail = Math.max(box.width - 12, 120);
    let fit = Math.floor(avail / this.map.width);
    if (this.fitHeight) fit = Math.min(fit, Math.floor(Math.max(this.fitHeight(), 120) / this.map.height));
    const cell = Math.max(this.minCell, Math.min(this.maxCell, fit));
    if (cell === this.cell && this.canvas.width) { this.draw(); return; }
    this.cell = cell;
    const w = cell * this.map.width, h = cell * this.map.height;
    const dpr = window.devicePixelRatio || 1;
    this.canvas.width = Math.round(w * dpr);
    this.canvas.height = Math.round(h * dpr);
    this.canvas.style.width = `${w}px`;
    this.canvas.style.height = `${h}px`;
    this.dpr = dpr;
    this.draw();
  }

  set(partial) { Object.assign(this.state, partial); this.draw(); }

  /** The cell under a mouse event, or null. */
  cellAt(ev) {
    const rect = this.canvas.getBoundingClientRect();
    const c = Math.floor(((ev.clientX - rect.left) / rect.width) * this.map.width);
    const r = Math.floor(((ev.clientY - rect.top) / rect.height) * this.map.height);
    if (r < 0 || c < 0 || r >= this.map.height || c >= this.map.width) return null;
    return [r, c];
  }

  draw() {
    const ctx = this.canvas.getContext("2d");
    const { map, cell: s } = this;
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    ctx.clearRect(0, 0, map.width * s, map.height * s);
    for (let r = 0; r < map.height; r++) {
      for (let c = 0; c < map.width; c++) {
        const o = map.grid[r][c];
        const x = c * s, y = r * s;
        ctx.fillStyle = OBJECT_FILL[o];
        ctx.fillRect(x, y, s, s);
        const mark = OBJECT_MARK[o];
        if (mark && s >= 10) drawObject(ctx, o, x, y, s, mark);
      }
    }
    // region centres: the cells that emit events
    for (let r = 0; r < map.height; r++) {
      for (let c = 0; c < map.width; c++) {
        const k = map.labels[r][c];
        if (k == null) continue;
        const x = c * s, y = r * s;
        ctx.fillStyle = REGIONS[k].color;
        ctx.globalAlpha = 0.88;
        ctx.fillRect(x + 1, y + 1, s - 2, s - 2);
        ctx.globalAlpha = 1;
      }
    }
    // grid lines
    if (s >= 10) {
      ctx.strokeStyle = "rgba(40, 40, 60, 0.10)";
      ctx.lineWidth = 1;
      ctx.beginPath();
      for (let r = 0; r <= map.height; r++) { ctx.moveTo(0, r * s + 0.5); ctx.lineTo(map.width * s, r * s + 0.5); }
      for (let c = 0; c <= map.width; c++) { ctx.moveTo(c * s + 0.5, 0); ctx.lineTo(c * s + 0.5, map.height * s); }
      ctx.stroke();
    }
    const st = this.state;
    if (st.route && st.route.length > 1) this.polyline(ctx, st.route, "rgba(20, 20, 40, 0.45)", Math.max(2, s * 0.08), [s * 0.2, s * 0.2]);
    if (st.path && st.path.length > 1) this.polyline(ctx, st.path, "rgba(17, 24, 39, 0.7)", Math.max(2, s * 0.12));
    for (const m of st.marks || []) {
      const [r, c] = m.cell;
      ctx.strokeStyle = m.color;
      ctx.lineWidth = Math.max(2, s * 0.08);
      ctx.strokeRect(c * s + 3.5, r * s + 3.5, s - 7, s - 7);
    }
    if (st.path && st.path.length) {
      const [r, c] = st.path[0];
      ctx.fillStyle = "#111827";
      ctx.beginPath();
      ctx.arc(c * s + s / 2, r * s + s / 2, Math.max(2, s * 0.16), 0, Math.PI * 2);
      ctx.fill();
    }
    // region keys on top of the path, so they stay legible
    if (s >= 18) {
      ctx.font = `650 ${Math.round(s * 0.36)}px system-ui, sans-serif`;
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      for (let r = 0; r < map.height; r++) {
        for (let c = 0; c < map.width; c++) {
          const k = map.labels[r][c];
          if (k == null) continue;
          ctx.lineWidth = 3;
          ctx.strokeStyle = REGIONS[k].color;
          ctx.strokeText(REGIONS[k].key, c * s + s / 2, r * s + s / 2 + 1);
          ctx.fillStyle = "#fff";
          ctx.fillText(REGIONS[k].key, c * s + s / 2, r * s + s / 2 + 1);
        }
      }
    }
    if (st.suggest) {
      const [r, c] = st.suggest;
      ctx.strokeStyle = "#f59f00";
      ctx.lineWidth = Math.max(3, s * 0.16);
      ctx.setLineDash([]);
      ctx.beginPath();
      ctx.arc(c * s + s / 2, r * s + s / 2, s * 0.62, 0, Math.PI * 2);
      ctx.stroke();
      ctx.strokeStyle = "#ffffff";
      ctx.lineWidth = Math.max(1, s * 0.05);
      ctx.beginPath();
      ctx.arc(c * s + s / 2, r * s + s / 2, s * 0.62, 0, Math.PI * 2);
      ctx.stroke();
    }
    if (st.errorCell) {
      const [r, c] = st.errorCell;
      ctx.strokeStyle = "#dc2626";
      ctx.lineWidth = Math.max(3, s * 0.14);
      ctx.setLineDash([]);
      ctx.strokeRect(c * s + 1.5, r * s + 1.5, s - 3, s - 3);
    }
    if (st.cursor) {
      const [r, c] = st.cursor;
      ctx.strokeStyle = "#111827";
      ctx.lineWidth = Math.max(2, s * 0.1);
      ctx.setLineDash([Math.max(2, s * 0.18), Math.max(2, s * 0.12)]);
      ctx.strokeRect(c * s + 2, r * s + 2, s - 4, s - 4);
      ctx.setLineDash([]);
    }
    if (st.agent) drawAgent(ctx, st.agent, s);
  }

  polyline(ctx, cells, color, width, dash = []) {
    const s = this.cell;
    ctx.strokeStyle = color;
    ctx.lineWidth = width;
    ctx.lineJoin = "round";
    ctx.lineCap = "round";
    ctx.setLineDash(dash);
    ctx.beginPath();
    cells.forEach(([r, c], i) => {
      const x = c * s + s / 2, y = r * s + s / 2;
      if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y);
    });
    ctx.stroke();
    ctx.setLineDash([]);
  }
}

function drawObject(ctx, o, x, y, s, color) {
  const cx = x + s / 2, cy = y + s / 2, u = s * 0.22;
  ctx.fillStyle = color;
  ctx.beginPath();
  if (o === 0) { // building: a block with a roof line
    ctx.fillRect(cx - u, cy - u * 0.8, 2 * u, 1.8 * u);
  } else if (o === 2) { // tree: a crown
    ctx.arc(cx, cy, u * 1.05, 0, Math.PI * 2);
    ctx.fill();
  } else if (o === 3) { // rock: a triangle
    ctx.moveTo(cx - u * 1.2, cy + u * 0.9);
    ctx.lineTo(cx, cy - u);
    ctx.lineTo(cx + u * 1.2, cy + u * 0.9);
    ctx.closePath();
    ctx.fill();
  } else if (o === 4) { // barrel: a rounded drum
    ctx.ellipse(cx, cy, u * 0.8, u * 1.1, 0, 0, Math.PI * 2);
    ctx.fill();
  } else if (o === 5) { // tile: a small diamond
    ctx.moveTo(cx, cy - u * 0.7);
    ctx.lineTo(cx + u * 0.7, cy);
    ctx.lineTo(cx, cy + u * 0.7);
    ctx.lineTo(cx - u * 0.7, cy);
    ctx.closePath();
    ctx.fill();
  }
}

function drawAgent(ctx, [r, c], s) {
  const cx = c * s + s / 2, cy = r * s + s / 2;
  const R = Math.max(4, s * 0.36);
  ctx.save();
  ctx.shadowColor = "rgba(0,0,0,0.35)";
  ctx.shadowBlur = s * 0.2;
  ctx.fillStyle = "#111827";
  ctx.beginPath();
  ctx.arc(cx, cy, R, 0, Math.PI * 2);
  ctx.fill();
  ctx.restore();
  ctx.strokeStyle = "#fff";
  ctx.lineWidth = Math.max(1.5, s * 0.07);
  ctx.beginPath();
  ctx.arc(cx, cy, R * 0.62, 0, Math.PI * 2);
  ctx.stroke();
  // rotor arms of the aerial vehicle
  ctx.beginPath();
  ctx.moveTo(cx - R * 0.45, cy - R * 0.45); ctx.lineTo(cx + R * 0.45, cy + R * 0.45);
  ctx.moveTo(cx + R * 0.45, cy - R * 0.45); ctx.lineTo(cx - R * 0.45, cy + R * 0.45);
  ctx.stroke();
}
