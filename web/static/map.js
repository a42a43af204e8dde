// The grid world in the browser: colours, drawing on a canvas, the subgoal-event rule, replay
// and a shortest-route search (the same rules as server/learning/world.py and planner.py).

/** Every move a world may have, in the server's order: a 4-move world has the first four. */
export const MOVES = [
  ["up", -1, 0], ["down", 1, 0], ["left", 0, -1], ["right", 0, 1],
  ["up-left", -1, -1], ["up-right", -1, 1], ["down-left", 1, -1], ["down-right", 1, 1],
];
const DELTA = Object.fromEntries(MOVES.map(([name, dr, dc]) => [name, [dr, dc]]));

/**
 * Colours for a world that names none, picked by index: every region colour carries white
 * labels at WCAG AA contrast (4.5:1 or more), and the object fills are light backgrounds.
 */
export const REGION_PALETTE = ["#6741d9", "#087f5b", "#b3500b", "#1864ab", "#c2255c", "#5c6b00", "#0b7285", "#8a5a00"];
const OBJECT_PALETTE = ["#f2efe9", "#eef4e6", "#e9edf3", "#f6f1e4", "#efe9f3", "#e6f0ef", "#f3ece6", "#ecebe4"];
const WALL_FILL = "#3d4350";

// -- colour arithmetic (WCAG 2 relative luminance and contrast) -------------------------------
const rgb = (hex) => [1, 3, 5].map((i) => parseInt(hex.slice(i, i + 2), 16));
const toHex = (c) => `#${c.map((x) => Math.round(x).toString(16).padStart(2, "0")).join("")}`;
/** `a` mixed with `b`, `t` of `a`. */
export function mix(a, b, t) { const x = rgb(a), y = rgb(b); return toHex(x.map((v, i) => t * v + (1 - t) * y[i])); }
export function luminance(hex) {
  const [r, g, b] = rgb(hex).map((v) => { const c = v / 255; return c <= 0.03928 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4; });
  return 0.2126 * r + 0.7152 * g + 0.0722 * b;
}
export function contrast(a, b) {
  const la = luminance(a), lb = luminance(b);
  return (Math.max(la, lb) + 0.05) / (Math.min(la, lb) + 0.05);
}
/** Text colour for labels drawn on `bg`: white, or black where white falls short of AA. */
export function inkOn(bg) { return contrast(bg, "#ffffff") >= 4.5 || contrast(bg, "#ffffff") >= contrast(bg, "#000000") ? "#ffffff" : "#000000"; }

/**
 * How a world looks in the browser, from the map's `world` as the server sends it: objects
 * (name, blocks, fill; `region`: the region type it makes, if any), region types (key, name,
 * colour, label ink) and the moves. Colours the world gives are kept; the rest come from the
 * palettes above.
 */
const looks = new WeakMap();
export function worldLook(world) {
  if (!world || !Array.isArray(world.objects) || !Array.isArray(world.regions)) {
    throw new Error("the server sent a map without its world");
  }
  if (looks.has(world)) return looks.get(world);
  const names = world.objects.map((o) => o.name);
  const regions = world.regions.map((r, k) => {
    const color = r.colour || REGION_PALETTE[k % REGION_PALETTE.length];
    const object = typeof r.object === "number" ? r.object : names.indexOf(r.object);
    return { k, key: `R${k}`, name: r.name, object, color, ink: inkOn(color) };
  });
  let plain = 0;
  const objects = world.objects.map((o, i) => {
    const region = regions.find((r) => r.object === i) || null;
    // the first object that is neither a region's nor a wall is the ground, drawn plain; any
    // other such object gets a small mark of its own
    const ground = !o.blocks && !region && plain === 0;
    let fill = o.colour;
    if (!fill) fill = o.blocks ? WALL_FILL : region ? mix(region.color, "#ffffff", 0.16) : OBJECT_PALETTE[plain % OBJECT_PALETTE.length];
    if (!o.blocks && !region) plain++;
    return { name: o.name, blocks: !!o.blocks, fill, region, marked: !o.blocks && !region && !ground };
  });
  const moves = MOVES.slice(0, world.moves === 8 ? 8 : 4).map(([name]) => name);
  const look = { objects, regions, moves, diagonal: moves.length === 8, labelling: world.labelling };
  looks.set(world, look);
  return look;
}

// The world the page's chips, legend and words speak of (a page shows one map's world).
let shown = null;
/** Use `world` (a map's `world`) for the chips, the legend and region names; returns its look. */
export function useWorld(world) { shown = worldLook(world); return shown; }
export function shownWorld() { return shown; }
const regionOf = (k) => (shown ? shown.regions[k] : null);

export function regionName(k) {
  const r = regionOf(k);
  return r ? `${r.key} ${r.name}` : `symbol ${k}`;
}

/** A word in plain words with the world's names: "visit charger, then dock". */
export function wordWords(word) {
  if (!word || !word.length) return "visit no region";
  return `visit ${word.map((k) => { const r = regionOf(k); return r ? r.name : `symbol ${k}`; }).join(", then ")}`;
}

/** The symbol an edge label of the server's DFA drawing names (`R2`, or a region name), or -1. */
export function symbolOf(text) {
  if (!shown) return -1;
  const m = /^R(\d+)$/.exec(text);
  if (m && Number(m[1]) < shown.regions.length) return Number(m[1]);
  return shown.regions.findIndex((r) => r.name === text);
}

/** A coloured chip for one region type (the word's symbols, legends, counterexamples). */
export function regionChip(k, extraClass = "") {
  const r = regionOf(k);
  const chip = document.createElement("span");
  chip.className = `chip region-${k} ${extraClass}`.trim();
  chip.style.setProperty("--region", r ? r.color : "#666");
  chip.style.setProperty("--region-ink", r ? r.ink : "#fff");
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
  for (const r of shown ? shown.regions : []) {
    const item = document.createElement("span");
    item.className = "legend-item";
    const sw = document.createElement("span");
    sw.className = "swatch";
    sw.style.background = r.color;
    item.append(sw, `${r.key} ${r.name}`);
    box.append(item);
  }
  if (shown && shown.objects.some((o) => o.blocks)) {
    const item = document.createElement("span");
    item.className = "legend-item legend-wall";
    const sw = document.createElement("span");
    sw.className = "swatch wall";
    sw.style.background = shown.objects.find((o) => o.blocks).fill;
    item.append(sw, `wall (${shown.objects.filter((o) => o.blocks).map((o) => o.name).join(", ")}): no way through`);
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

/** Whether a cell's object blocks movement (a wall). */
export function blocked(map, cell) {
  return worldLook(map.world).objects[map.grid[cell[0]][cell[1]]].blocks;
}

/** The map's world's moves (4, or 8 with the diagonals). */
export function movesOf(map) { return worldLook(map.world).moves; }

/** Where `action` takes the agent: a move off the grid or into a wall stays put (`walls: false`:
 * only the grid's edge stops it). */
export function step(map, cell, action, { walls = true } = {}) {
  const d = DELTA[action];
  if (!d || !movesOf(map).includes(action)) return cell;
  const r = cell[0] + d[0];
  const c = cell[1] + d[1];
  if (r < 0 || c < 0 || r >= map.height || c >= map.width || (walls && blocked(map, [r, c]))) return cell;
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
  const look = worldLook(map.world);
  const wall = (i) => look.objects[map.grid[Math.floor(i / W)][i % W]].blocks;
  const moves = look.moves;
  const starts = start ? [start[0] * W + start[1]] : Array.from({ length: N }, (_, i) => i);
  for (const s of starts) {
    if (wall(s)) continue;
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
      while (prev[cur] >= 0) { actions.push(moves[act[cur]]); cur = prev[cur]; }
      actions.reverse();
      const s = cur % N;
      return { start: [Math.floor(s / W), s % W], actions };
    }
    const r = Math.floor(i / W), c = i % W;
    for (let a = 0; a < moves.length; a++) {
      const [dr, dc] = DELTA[moves[a]];
      const r2 = r + dr, c2 = c + dc;
      if (r2 < 0 || c2 < 0 || r2 >= H || c2 >= W) continue;
      const j = r2 * W + c2;
      if (wall(j)) continue;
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

/** An unlabelled open cell near the middle of the map (a start for a free demonstration). */
export function centralFreeCell(map) {
  const cr = (map.height - 1) / 2, cc = (map.width - 1) / 2;
  let best = [0, 0], bd = Infinity;
  for (let r = 0; r < map.height; r++) {
    for (let c = 0; c < map.width; c++) {
      if (map.labels[r][c] != null || blocked(map, [r, c])) continue;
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
    const look = worldLook(map.world);
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    ctx.clearRect(0, 0, map.width * s, map.height * s);
    for (let r = 0; r < map.height; r++) {
      for (let c = 0; c < map.width; c++) {
        const o = look.objects[map.grid[r][c]];
        const x = c * s, y = r * s;
        ctx.fillStyle = o.fill;
        ctx.fillRect(x, y, s, s);
        if (o.blocks) drawWall(ctx, x, y, s, o.fill);
        else if (o.region && s >= 10) drawObject(ctx, o.region.k, x, y, s, mix(o.region.color, o.fill, 0.5));
        else if (o.marked && s >= 10) drawDot(ctx, x, y, s, mix("#6b6152", o.fill, 0.35));
      }
    }
    // labelled cells: the ones that emit events
    for (let r = 0; r < map.height; r++) {
      for (let c = 0; c < map.width; c++) {
        const k = map.labels[r][c];
        if (k == null) continue;
        ctx.fillStyle = look.regions[k].color;
        ctx.fillRect(c * s + 1, r * s + 1, s - 2, s - 2);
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
          const reg = look.regions[k];
          ctx.lineWidth = 3;
          ctx.strokeStyle = reg.color;
          ctx.strokeText(reg.key, c * s + s / 2, r * s + s / 2 + 1);
          ctx.fillStyle = reg.ink;
          ctx.fillText(reg.key, c * s + s / 2, r * s + s / 2 + 1);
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

/** A region type's object: one shape per region type (block, crown, drum, peak, diamond...). */
function drawObject(ctx, k, x, y, s, color) {
  const cx = x + s / 2, cy = y + s / 2, u = s * 0.22;
  ctx.fillStyle = color;
  ctx.beginPath();
  const poly = (pts) => { pts.forEach(([px, py], i) => (i ? ctx.lineTo(cx + px * u, cy + py * u) : ctx.moveTo(cx + px * u, cy + py * u))); ctx.closePath(); ctx.fill(); };
  switch (k % 8) {
    case 0: ctx.fillRect(cx - u, cy - u * 0.8, 2 * u, 1.8 * u); break; // a block
    case 1: ctx.arc(cx, cy, u * 1.05, 0, Math.PI * 2); ctx.fill(); break; // a crown
    case 2: ctx.ellipse(cx, cy, u * 0.8, u * 1.1, 0, 0, Math.PI * 2); ctx.fill(); break; // a drum
    case 3: poly([[-1.2, 0.9], [0, -1], [1.2, 0.9]]); break; // a peak
    case 4: poly([[0, -1], [1, 0], [0, 1], [-1, 0]]); break; // a diamond
    case 5: poly([[-1, -0.35], [-0.35, -0.35], [-0.35, -1], [0.35, -1], [0.35, -0.35], [1, -0.35], [1, 0.35],
      [0.35, 0.35], [0.35, 1], [-0.35, 1], [-0.35, 0.35], [-1, 0.35]]); break; // a cross
    case 6: poly([[-0.5, -0.9], [0.5, -0.9], [1, 0], [0.5, 0.9], [-0.5, 0.9], [-1, 0]]); break; // a hexagon
    default: poly([[-1, 0.9], [1, 0.9], [0, -1]].map(([px, py]) => [px, -py])); break; // a funnel
  }
}

/** An object no region type is made of (the paper's tiles, say): a small diamond. */
function drawDot(ctx, x, y, s, color) {
  const cx = x + s / 2, cy = y + s / 2, u = s * 0.22 * 0.7;
  ctx.fillStyle = color;
  ctx.beginPath();
  ctx.moveTo(cx, cy - u); ctx.lineTo(cx + u, cy); ctx.lineTo(cx, cy + u); ctx.lineTo(cx - u, cy);
  ctx.closePath();
  ctx.fill();
}

/** A blocking cell: its fill with a brick pattern, so it reads as a wall in any colour. */
function drawWall(ctx, x, y, s, fill) {
  if (s < 6) return;
  ctx.strokeStyle = mix(fill, luminance(fill) > 0.4 ? "#000000" : "#ffffff", 0.72);
  ctx.lineWidth = Math.max(1, s * 0.05);
  ctx.beginPath();
  const h = s / 2;
  ctx.moveTo(x, y + h + 0.5); ctx.lineTo(x + s, y + h + 0.5);
  ctx.moveTo(x + s / 2 + 0.5, y); ctx.lineTo(x + s / 2 + 0.5, y + h);
  ctx.moveTo(x + 0.5, y + h); ctx.lineTo(x + 0.5, y + s);
  ctx.stroke();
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
