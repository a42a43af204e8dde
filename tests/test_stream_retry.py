"""The job page's event stream (web/static/api.js, run under Node with a stubbed fetch): a
429 (the token's streams are all taken, by other tabs) or a 503 is tried again with a
growing, jittered backoff until a slot frees, where it used to be final; other 4xx stay
final."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

API_JS = Path(__file__).resolve().parents[1] / "web" / "static" / "api.js"

SCRIPT = """
const { Api, ApiError } = await import(process.argv.at(-2));
const plan = JSON.parse(process.argv.at(-1));
const pauses = [];
globalThis.setTimeout = (fn, ms) => { pauses.push(ms); queueMicrotask(fn); return 0; };
let calls = 0;
globalThis.fetch = async () => {
  const status = plan[calls++];
  if (status === undefined || status === 200) {
    const body = new ReadableStream({ start(c) {
      c.enqueue(new TextEncoder().encode('id: 7\\nevent: status\\ndata: {"status": "waiting"}\\n\\n'));
      c.close(); } });
    return { ok: true, status: 200, body, headers: new Headers() };
  }
  return { ok: false, status, headers: new Headers({ "Retry-After": "1" }),
           json: async () => ({ detail: "too many streams" }) };
};
const got = [], states = [];
let error = null;
try {
  await new Api("t").events("job", (e) => got.push(e), { onState: (s) => states.push(s) });
} catch (e) { error = e instanceof ApiError ? e.status : String(e); }
console.log(JSON.stringify({ calls, pauses, got, states, error }));
"""


def _run(plan: list[int]) -> dict:
    if shutil.which("node") is None:
        pytest.skip("node is not installed")
    out = subprocess.run(["node", "--input-type=module", "-e", SCRIPT, "--", API_JS.as_uri(),
                          json.dumps(plan)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_a_429_is_retried_with_a_growing_backoff_until_the_stream_opens():
    r = _run([429, 429, 503, 429, 200])
    assert r["error"] is None and r["calls"] == 5
    assert [e["id"] for e in r["got"]] == [7]
    assert r["states"] == ["busy"] * 4 + ["live", "ended"]
    assert all(p >= 1000 * 0.75 for p in r["pauses"])  # never sooner than Retry-After allows
    assert r["pauses"][-1] > r["pauses"][0]  # backing off


def test_other_refusals_stay_final():
    r = _run([403])
    assert r["error"] == 403 and r["calls"] == 1 and r["states"] == ["error"]
