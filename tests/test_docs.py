"""Every command in the docs runs: README.md and docs/*.md.

The convention: a ```bash block holds commands and a ```python block code, both run here;
anything else (```text, ```json) is only shown (```json blocks must parse). A file's runnable
blocks run in order as one bash session (``set -euo pipefail``), so a variable set in one
block is there in the next, from a temporary directory that looks like the repository root
(its files linked in, so nothing a command writes lands in the checkout). What a session
changes before it runs (:func:`rewrite`, one rule per kind of command):

* commands that are CI's own (``bash scripts/setup.sh``, ``bash scripts/test.sh``) are checked
  against ``.ci/run`` instead of run here (this suite is what the second one runs);
* long commands run in a smoke mode: the documented command with tiny budgets appended (the
  last value of an option wins), e.g. ``atig reproduce --quick`` on one task; the README's
  main job (``atig run``, about a minute) runs as documented;
* a command on a MiniGrid map runs where the optional ``minigrid`` extra is installed (CI's
  ``scripts/setup.sh --dev`` installs it) and is skipped elsewhere;
* ``docker compose`` needs a Docker daemon: the compose file is validated instead (the same
  check ``scripts/test.sh`` makes);
* a server's port 8000 becomes a free one, ``0.0.0.0`` becomes loopback, and the example
  PostgreSQL URL becomes a throwaway database.

A documented command that fails fails its file's test. The sessions are end-to-end learning
runs, marked ``slow``; the checks of what they don't run (CI's commands, the compose file,
links, JSON, the command table) are fast.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.M | re.S)
#: where the repository's own files come from in a session's directory (linked, read only)
LINKED = (".venv", "scripts", "server", "client", "experiments", "benchmarks", "testkit",
          "migrations", "web", "pyproject.toml", "alembic.ini", "docker-compose.yml", "Dockerfile", ".ci")
#: the example PostgreSQL URL of docs/team-install.md
EXAMPLE_PG_URL = "postgresql+psycopg://atig:PASSWORD@db.example.org:5432/atig"
#: tiny budgets appended to a long command in smoke mode (argparse: the last value wins)
SMOKE = {
    ".venv/bin/atig run": "--size 8 8 --max-steps 20",
    ".venv/bin/atig reproduce": "--quick --tasks task3 --test-maps 1 --no-progress --out reproduce",
    ".venv/bin/python -m benchmarks.effort": "--tasks task3 --noise 0 --seeds 1 --test-maps 1 "
                                             "--workers 1",
    ".venv/bin/python -m benchmarks.irl_step": "--sizes 20 --impl ours --warmup 1 --steps 2",
    ".venv/bin/python -m benchmarks.end_to_end": "--tasks task3 --sizes 16 --reference-words 1",
    ".venv/bin/python -m benchmarks.api_load": "--seconds 2 --demonstrators 2",
    ".venv/bin/python -m benchmarks.jobs_throughput": "--workers 1 --jobs 1 --idle-seconds 1 "
                                                      "--rounds 1",
    ".venv/bin/python -m benchmarks.lab_load": "--seconds 5 --jobs 2 --demonstrators 1 "
                                               "--jobs-per-demonstrator 2 --idle-seconds 1 "
                                               "--map-size 8",
    ".venv/bin/python -m benchmarks.queries": "",
    ".venv/bin/python -m benchmarks.task_family": "--tasks 2 --workers 1",
    ".venv/bin/python -m benchmarks.worlds": "--tasks 1 --maps 1 --workers 1 --worlds warehouse "
                                             "minigrid",
    ".venv/bin/python -m benchmarks.learned_reward_rl": "--quick",
}
#: benchmarks that compare with AALpy or imitation (``scripts/setup.sh --bench``)
NEEDS_COMPARATORS = (".venv/bin/python -m benchmarks.queries",
                     ".venv/bin/python -m benchmarks.task_family")
#: commands on MiniGrid maps need the optional extra (``scripts/setup.sh --dev`` installs it)
NEEDS_MINIGRID = re.compile(r"minigrid", re.I)
#: what CI runs itself: the set-up and the README's test command (``.ci/run``)
CI_COMMANDS = re.compile(r"^bash scripts/(setup\.sh(?P<flags>( --dev| --bench)*)|test\.sh)$")


@dataclass(frozen=True)
class Block:
    lang: str
    text: str


def blocks(path: Path) -> list[Block]:
    return [Block(m.group(1), m.group(2)) for m in FENCE.finditer(path.read_text())]


def commands(block: Block) -> list[str]:
    """The block's lines with continuations joined (comments stay: bash drops them)."""
    return block.text.replace("\\\n", " ").splitlines()


def rewrite(line: str, *, smoke: bool, port: int, pg_url: str | None) -> str:
    """One documented line as the session runs it (see the module's docstring)."""
    line = re.sub(r"(?<=[ :])8000\b", str(port), line).replace("0.0.0.0", "127.0.0.1")
    if pg_url is not None:
        line = line.replace(EXAMPLE_PG_URL, pg_url)
    code, hash_, comment = _split_comment(line)
    segments = []
    for seg in code.split(" && "):
        stripped = seg.strip()
        if CI_COMMANDS.match(stripped):
            seg = ": " + shlex.quote(stripped)  # CI's: checked in test_ci_runs_the_readme_commands
        elif stripped.startswith("docker compose "):
            seg = ".venv/bin/check-jsonschema --builtin-schema vendor.compose-spec docker-compose.yml"
        else:
            for prefix, extra in SMOKE.items():
                if not re.search(rf"(^|\s){re.escape(prefix)}(\s|$)", stripped):
                    continue
                if smoke or prefix != ".venv/bin/atig run":
                    seg = f"{stripped} {extra}".rstrip()
                if prefix in NEEDS_COMPARATORS:  # where they are installed
                    seg = f"{{ ! .venv/bin/python -c 'import aalpy' 2>/dev/null || {seg}; }}"
            if NEEDS_MINIGRID.search(stripped):  # where the extra is installed
                seg = f"{{ ! .venv/bin/python -c 'import minigrid' 2>/dev/null || {seg}; }}"
        segments.append(seg)
    return " && ".join(segments) + (hash_ + comment if hash_ else "")


def _split_comment(line: str) -> tuple[str, str, str]:
    """Code and a trailing ``# comment`` (a '#' outside quotes after a space)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i].rstrip(), "  #", line[i + 1:]
    return line, "", ""


def session_script(path: Path, *, smoke: bool, port: int, pg_url: str | None = None) -> str:
    parts = ["set -euo pipefail",
             # background servers and workers end with the session
             "trap 'kill $(jobs -p) 2>/dev/null || :' EXIT"]
    for b in blocks(path):
        if b.lang == "bash":
            parts += [rewrite(c, smoke=smoke, port=port, pg_url=pg_url) for c in commands(b)]
        elif b.lang == "python":
            parts.append(f".venv/bin/python - <<'DOCS_PYTHON'\n{b.text}DOCS_PYTHON")
    return "\n".join(parts) + "\n"


def runnable(path: Path) -> bool:
    return any(b.lang in ("bash", "python") for b in blocks(path))


def run_session(path: Path, tmp_path: Path, *, smoke: bool, pg_url: str | None = None,
                timeout: float = 600, extra: str = "") -> subprocess.CompletedProcess:
    from client.embedded import free_port

    for name in LINKED:
        if (ROOT / name).exists():
            (tmp_path / name).symlink_to(ROOT / name)
    (tmp_path / "docs").mkdir()  # what a command writes to docs/ lands here
    script = session_script(path, smoke=smoke, port=free_port(), pg_url=pg_url) + extra
    (tmp_path / "session.sh").write_text(script)
    # nothing of the suite's own settings or PostgreSQL cluster (PG*, PG_CLUSTER_CONF_ROOT):
    # a documented pg_virtualenv makes a cluster of its own, and other sessions get pg_url
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ATIG_", "PG"))}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", COLUMNS="100")
    proc = subprocess.run(["bash", "session.sh"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, (
        f"a command documented in {path.relative_to(ROOT)} failed (status {proc.returncode})\n"
        f"--- script ---\n{script}\n--- stdout ---\n{proc.stdout[-6000:]}\n"
        f"--- stderr ---\n{proc.stderr[-6000:]}")
    return proc


# -- which file runs how ----------------------------------------------------------------------
#: files whose commands need PostgreSQL (a throwaway database from the PG* variables)
POSTGRES = {"team-install.md"}
#: files whose commands run as documented, no budgets cut (the README's main job: a minute)
AS_DOCUMENTED = {"README.md"}


def _doc_files(select) -> list:
    return [pytest.param(p, id=p.name) for p in DOCS if runnable(p) and select(p.name)]


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("path", _doc_files(lambda n: n not in POSTGRES))
def test_doc_commands(path: Path, tmp_path: Path) -> None:
    """Every file's commands, in order: the README's main job as documented, a live server
    and a whole job (api.md), every benchmark with tiny budgets (benchmarks.md; the
    PostgreSQL one makes its own throwaway cluster)."""
    if "pg_virtualenv" in path.read_text() and not shutil.which("pg_virtualenv"):
        if os.environ.get("ATIG_REQUIRE_POSTGRES") == "1":
            pytest.fail(f"{path.name} runs pg_virtualenv, which is not installed")
        pytest.skip(f"{path.name} runs pg_virtualenv (scripts/setup.sh --dev installs it)")
    proc = run_session(path, tmp_path, smoke=path.name not in AS_DOCUMENTED, timeout=1700)
    if path.name == "README.md":
        assert "DFA equivalent to the task: True" in " ".join(proc.stdout.split())
        assert list(tmp_path.glob("runs/*/report.md"))


@pytest.mark.slow
@pytest.mark.postgres
@pytest.mark.parametrize("path", _doc_files(lambda n: n in POSTGRES))
def test_doc_commands_postgres(path: Path, tmp_path: Path, postgres_url: str) -> None:
    """The team install by hand: web process and workers on PostgreSQL. After the documented
    commands, a job's first step must be run by a worker (the web process runs none)."""
    check = """
id() { python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])'; }
auth="Authorization: Bearer $ATIG_ADMIN_TOKEN"
map=$(curl -sf -X POST $ATIG_URL/api/maps -H "$auth" -H 'Content-Type: application/json' \
  -d '{"generate": {"height": 8, "width": 8, "seed": 7}}' | id)
job=$(curl -sf -X POST $ATIG_URL/api/jobs -H "$auth" -H 'Content-Type: application/json' \
  -d "{\\"map_id\\": \\"$map\\"}" | id)
curl -sf -X POST "$ATIG_URL/api/jobs/$job/queries/lease?wait=60" -H "$auth" \
  | grep -q '"kind":"demonstrate"'
"""
    run_session(path, tmp_path, smoke=True, pg_url=postgres_url, extra=check)


# -- what the sessions don't run --------------------------------------------------------------
def _readme_commands() -> list[str]:
    return [c for b in blocks(ROOT / "README.md") if b.lang == "bash" for c in commands(b)
            if c.strip() and not c.lstrip().startswith("#")]


def test_readme_first_screen_has_the_two_commands() -> None:
    """The first screen: what it is, the main job end to end and the tests, a picture."""
    head = "\n".join((ROOT / "README.md").read_text().splitlines()[:40])
    assert "bash scripts/setup.sh && .venv/bin/atig run --task task3" in head
    assert "bash scripts/setup.sh --dev && bash scripts/test.sh" in head
    assert re.search(r"!\[[^\]]*\]\(docs/[\w-]+\.png\)|<img src=\"docs/[\w-]+\.png\"", head)


def test_ci_runs_the_readme_commands() -> None:
    """Each CI command the docs show is what .ci/run runs: its set-up (the README's with
    --dev, the most any doc asks of it) and the README's test command. The flags given to
    scripts/setup.sh are ones it takes."""
    ci = (ROOT / ".ci" / "run").read_text()
    assert re.search(r"^bash scripts/setup\.sh --dev$", ci, re.M)
    assert re.search(r"^exec bash scripts/test\.sh$", ci, re.M)
    setup = (ROOT / "scripts" / "setup.sh").read_text()
    shown = [seg.strip() for p in DOCS for b in blocks(p) if b.lang == "bash"
             for c in commands(b) for seg in _split_comment(c)[0].split(" && ")]
    ci_shown = [s for s in shown if CI_COMMANDS.match(s)]
    assert "bash scripts/test.sh" in ci_shown
    for s in ci_shown:
        for flag in (CI_COMMANDS.match(s).group("flags") or "").split():
            assert f"    {flag})" in setup, f"scripts/setup.sh takes no {flag}"


def test_compose_file_is_what_the_team_install_names() -> None:
    """``docker compose`` lines are validated, not run: the services they name exist."""
    compose = (ROOT / "docker-compose.yml").read_text()
    for p in DOCS:
        for b in blocks(p):
            for c in commands(b):
                for service in re.findall(r"--scale (\w+)=", c):
                    assert re.search(rf"^  {service}:$", compose, re.M), service


def test_json_blocks_parse() -> None:
    for p in DOCS:
        for b in blocks(p):
            if b.lang == "json":
                json.loads(b.text)


def test_every_atig_command_is_in_the_readme_table() -> None:
    out = subprocess.run([str(ROOT / ".venv" / "bin" / "atig"), "--help"], capture_output=True,
                         text=True, timeout=120, check=True).stdout
    names = re.search(r"\{([\w,-]+)\}", out).group(1).split(",")
    readme = (ROOT / "README.md").read_text()
    for name in names:
        assert f"| `atig {name}" in readme, f"`atig {name}` is missing from README's command table"


def test_links_resolve_and_stay_inside_the_repository() -> None:
    """Relative links and images point at files that ship; nothing points outside."""
    for p in DOCS:
        text = p.read_text()
        assert "../shared" not in text and "DESIGN.md" not in text, p.name
        for target in re.findall(r"\]\(([^)#\s]+)[^)]*\)|src=\"([^\"]+)\"", text):
            target = next(t for t in target if t)
            if re.match(r"\w+://", target):
                continue
            assert (p.parent / target).resolve().is_relative_to(ROOT), (p.name, target)
            assert (p.parent / target).exists(), f"{p.name} links to missing {target}"


def test_rewrite_rules() -> None:
    """The smoke rules do what the docstring says (a documented command kept, budgets added)."""
    r = rewrite("bash scripts/setup.sh && .venv/bin/atig run --task task3  # the main job",
                smoke=True, port=1234, pg_url=None)
    assert r == (": 'bash scripts/setup.sh' && .venv/bin/atig run --task task3 --size 8 8 "
                 "--max-steps 20  # the main job")
    assert rewrite(".venv/bin/atig run --task task3", smoke=False, port=1, pg_url=None) == \
        ".venv/bin/atig run --task task3"
    assert rewrite(".venv/bin/atig serve --host 0.0.0.0 --port 8000 &", smoke=True, port=4321,
                   pg_url=None) == ".venv/bin/atig serve --host 127.0.0.1 --port 4321 &"
    assert rewrite("export X=http://127.0.0.1:8000", smoke=True, port=5, pg_url=None) == \
        "export X=http://127.0.0.1:5"
    assert rewrite(f"export U={EXAMPLE_PG_URL}", smoke=True, port=5, pg_url="pg://x") == \
        "export U=pg://x"
    assert rewrite("pg_virtualenv -t -- .venv/bin/python -m benchmarks.api_load --json",
                   smoke=True, port=5, pg_url=None) == \
        "pg_virtualenv -t -- .venv/bin/python -m benchmarks.api_load --json --seconds 2 --demonstrators 2"
    assert rewrite(".venv/bin/python -m benchmarks.queries --json", smoke=True, port=5,
                   pg_url=None) == \
        ("{ ! .venv/bin/python -c 'import aalpy' 2>/dev/null"
         " || .venv/bin/python -m benchmarks.queries --json; }")
    assert rewrite(".venv/bin/atig run --map minigrid-corridor.json --task t.json", smoke=False,
                   port=5, pg_url=None) == \
        ("{ ! .venv/bin/python -c 'import minigrid' 2>/dev/null"
         " || .venv/bin/atig run --map minigrid-corridor.json --task t.json; }")
