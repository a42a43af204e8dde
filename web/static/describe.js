// The map in words, for whoever can't see the canvas: what it holds, where the agent is and which
// regions are near it (how many rows and columns away), so a membership question can be answered
// without sight.
import { labelAt, regionName, worldLook } from "./map.js";

/** "12 rows by 12 columns: R0 barrel (5 cells), R1 crate (4 cells), ...; 14 wall cells." */
export function mapWords(map) {
  const look = worldLook(map.world);
  const cells = new Map();
  let walls = 0;
  for (let r = 0; r < map.height; r++) {
    for (let c = 0; c < map.width; c++) {
      const k = labelAt(map, [r, c]);
      if (k != null) cells.set(k, (cells.get(k) || 0) + 1);
      if (look.objects[map.grid[r][c]].blocks) walls++;
    }
  }
  const regions = [...cells.keys()].sort((a, b) => a - b)
    .map((k) => `${regionName(k)} (${cells.get(k)} cell${cells.get(k) > 1 ? "s" : ""})`);
  return `The map has ${map.height} rows and ${map.width} columns. Regions: ${regions.join(", ") || "none"}` +
    `${walls ? `; ${walls} wall cell${walls > 1 ? "s" : ""}` : ""}. Rows count from the top, columns from the left, both from 0.`;
}

function offset(dr, dc) {
  const parts = [];
  if (dr) parts.push(`${Math.abs(dr)} ${dr < 0 ? "up" : "down"}`);
  if (dc) parts.push(`${Math.abs(dc)} ${dc < 0 ? "left" : "right"}`);
  return parts.join(" and ");
}

/** "in R0 barrel; nearest R1 crate 2 up and 1 left, R2 ..." for the agent at `cell`. */
export function nearWords(map, cell, most = 3) {
  const here = labelAt(map, cell);
  const nearest = new Map(); // region -> [distance, dr, dc]
  for (let r = 0; r < map.height; r++) {
    for (let c = 0; c < map.width; c++) {
      const k = labelAt(map, [r, c]);
      if (k == null || k === here) continue;
      const dr = r - cell[0], dc = c - cell[1];
      const d = Math.abs(dr) + Math.abs(dc);
      if (!nearest.has(k) || d < nearest.get(k)[0]) nearest.set(k, [d, dr, dc]);
    }
  }
  const near = [...nearest.entries()].sort((a, b) => a[1][0] - b[1][0]).slice(0, most)
    .map(([k, [, dr, dc]]) => `${regionName(k)} ${offset(dr, dc)}`);
  const where = here == null ? "on no region" : `in ${regionName(here)}`;
  return `${where}${near.length ? `; nearest: ${near.join(", ")}` : ""}`;
}
