"""The `atig` command line: serve, worker, run (the main job, embedded), oracle, jobs, reproduce."""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
import threading
import time
from pathlib import Path

from rich.console import Console
from rich.live import Live
from rich.table import Table

from server.vocabulary import JobStatus

console = Console()


# -- serve -----------------------------------------------------------------------------------------
def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from server.api.auth import ensure_admin_token
    from server.app import HTTP_PROTOCOL, create_app
    from server.settings import Settings

    overrides = {}
    if args.database_url:
        overrides["database_url"] = args.database_url
    settings = Settings(**overrides)
    app = create_app(settings)
    # migrate and settle the admin token before serving, so the operator sees it here
    db = app.state.db
    db.migrate()
    token = ensure_admin_token(db, settings.admin_token)
    if token:
        console.print(f"[bold]admin token[/] (generated now, stored hashed, shown once): {token}")
    elif not settings.admin_token:
        console.print("admin token: the one generated at first start (set ATIG_ADMIN_TOKEN to replace it)")
    console.print(f"ATIG-DIRL on http://{args.host}:{args.port}  (API docs at /docs)")
    # open event streams would otherwise hold a SIGTERM off for as long as they stay open
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level,
                timeout_graceful_shutdown=5, http=HTTP_PROTOCOL)
    return 0


# -- worker ----------------------------------------------------------------------------------------
def cmd_worker(args: argparse.Namespace) -> int:
    import logging

    from server.jobs.worker import run_worker
    from server.settings import Settings

    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    overrides = {"executor": "procrastinate"}
    if args.database_url:
        overrides["database_url"] = args.database_url
    settings = Settings(**overrides)
    try:
        run_worker(settings, name=args.name, concurrency=args.concurrency,
                   threads=args.threads)
    except ValueError as exc:  # not a PostgreSQL database
        console.print(f"[red]{exc}[/]")
        return 2
    except KeyboardInterrupt:
        pass
    return 0


# -- run -------------------------------------------------------------------------------------------
def _dfa_table(dfa, names) -> Table:
    t = Table(title="learned DFA", show_lines=False)
    t.add_column("state")
    for a in range(dfa.n_symbols):
        t.add_column(names[a])
    for q in range(dfa.n_states):
        mark = ("→ " if q == dfa.initial else "") + dfa.name(q) + (" ✓" if q in dfa.accepting else "")
        t.add_row(mark, *[dfa.name(dfa.step(q, a)) for a in range(dfa.n_symbols)])
    return t


def cmd_run(args: argparse.Namespace) -> int:
    from server.learning.dfa import DFA, DFAFormatError, load_task
    from server.learning.svg import dfa_svg
    from server.threads import apply_torch_threads

    from .api import FINISHED, ApiError, AtigClient
    from .embedded import EmbeddedServer
    from .oracle import ScriptedOracle

    apply_torch_threads()
    try:
        map_body, world = _map_request(args)
        task = load_task(args.task, world)
    except DFAFormatError as exc:
        console.print(f"[red]the task doesn't fit the map's world: {exc}[/]")
        return 2
    except ValueError as exc:
        console.print(f"[red]{exc}[/]")
        return 2
    h, w = (len(map_body["grid"]), len(map_body["grid"][0])) if "grid" in map_body else args.size
    run_dir = Path(args.out) / time.strftime("%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(16)
    t0 = time.monotonic()
    with EmbeddedServer(run_dir, token) as srv:
        admin = AtigClient(srv.url, token)
        try:
            m = admin.create_map(map_body)
        except ApiError as exc:
            console.print(f"[red]the map was refused: {exc}[/]")
            return 2
        h, w = m["height"], m["width"]
        params: dict[str, int] = {"seed": args.seed}  # everything else: the service's defaults
        if args.demos is not None:
            params["demonstrations_per_word"] = args.demos
        if args.max_steps:
            params["max_steps"] = args.max_steps
        # "irl": IRL alone, given the task (the oracle only demonstrates it)
        job = admin.create_job(m["id"], args.method, params,
                               task=task.to_json() if args.method == "irl" else None)
        stop = threading.Event()
        oracle = ScriptedOracle(AtigClient(srv.url, job["demonstrator_token"]), job["id"], task,
                                seed=args.seed, stop=stop, noise=args.noise)
        worker = threading.Thread(target=oracle.run, kwargs={"poll": 1.0}, daemon=True)
        worker.start()
        state = job
        with Live(console=console, refresh_per_second=4, transient=True) as live:
            while state["status"] not in FINISHED:
                time.sleep(0.25)
                state = admin.job(job["id"])
                sr = state["success_ratio"]
                live.update(
                    f"[bold]{state['status']}[/] · {state['phase']} · iteration {state['iteration']}"
                    f" · questions {state['questions_answered']}/{state['questions_asked']}"
                    f" · success {'-' if sr is None else f'{sr:.3f}'}"
                    f" · effort {_effort_text(state['effort'])}"
                    f" · {time.monotonic() - t0:.0f}s")
        stop.set()
        worker.join(timeout=10)
        hyps = admin.hypotheses(job["id"])
        wall = time.monotonic() - t0
        bundle = _export_quietly(admin, job["id"], run_dir / "bundle")
    effort = state["effort"]
    if not hyps:
        console.print(f"[red]job {state['status']}[/]: {state.get('error') or state['phase']}")
        return 1
    dfa = DFA.from_json(hyps[-1]["dfa"])
    exact = dfa.equivalent(task)
    console.print(_dfa_table(dfa, world.short_names))
    colour = "green" if state["status"] == JobStatus.SUCCEEDED else "red"
    console.print(f"job [bold {colour}]{state['status']}[/]"
                  + ("" if state["status"] == JobStatus.SUCCEEDED else f": {state.get('error')}"))
    console.print(f"success ratio on the training map: [bold]{state['success_ratio']:.3f}[/]")
    console.print(f"demonstrator's effort: {_effort_text(effort)}")
    console.print(f"DFA equivalent to the task: [bold]{exact}[/] · iterations: {state['iteration']}"
                  f" · questions put to the demonstrator: {state['questions_answered']}"
                  f" · wall time: [bold]{wall:.1f}s[/]")
    report = {"task": args.task, "map": {"height": h, "width": w, "seed": args.map_seed},
              "job_id": job["id"], "status": state["status"], "error": state.get("error"),
              "effort": effort, "noise": args.noise,
              "dfa": dfa.to_json(), "dfa_equivalent_to_task": exact,
              "success_ratio": state["success_ratio"], "iterations": state["iteration"],
              "questions": state["questions_answered"], "history": state["history"],
              "wall_seconds": round(wall, 2), "bundle": str(bundle) if bundle else None}
    (run_dir / "report.json").write_text(json.dumps(report, indent=2))
    (run_dir / "dfa.svg").write_text(dfa_svg(dfa, list(world.short_names)))
    (run_dir / "dfa.dot").write_text(dfa.to_dot())
    lines = [f"# ATIG-DIRL run: {args.task} on a {h}x{w} map (seed {args.map_seed})", "",
             f"- job **{state['status']}**"
             + ("" if state["status"] == JobStatus.SUCCEEDED else f": {state.get('error')}"),
             f"- DFA equivalent to the task: **{exact}** ({dfa.n_states} states)",
             f"- demonstrator's effort: {_effort_text(effort)}",
             f"- success ratio on the training map: **{state['success_ratio']:.3f}**",
             f"- iterations: {state['iteration']}; questions: {state['questions_answered']}",
             f"- wall time: {wall:.1f} s", "", "![learned DFA](dfa.svg)", "",
             "| iteration | states | training steps | success | counterexample (source) |",
             "|---|---|---|---|---|"]
    for it in state["history"]:
        cx = it.get("counterexample")
        lines.append(f"| {it['iteration']} | {it['states']} | {it['training_steps']} | "
                     f"{it['success_ratio'] if it['success_ratio'] is not None else '-'} | "
                     f"{cx if cx else '-'} ({it.get('counterexample_source') or '-'}) |")
    (run_dir / "report.md").write_text("\n".join(lines) + "\n")
    console.print(f"report: {run_dir / 'report.md'}"
                  + (f"; reward bundle: {bundle}" if bundle else ""))
    return 0 if exact and state["status"] == JobStatus.SUCCEEDED else 1


def _export_quietly(admin, job_id: str, directory: Path) -> Path | None:
    """The job's bundle in ``directory``, or None (said) when the job has no model."""
    from .api import ApiError

    try:
        return admin.export(job_id, directory)
    except ApiError as exc:
        console.print(f"[yellow]no reward bundle: {exc.detail}[/]")
        return None


def _map_request(args: argparse.Namespace):
    """The ``POST /api/maps`` body of a run and its world: ``--map FILE`` (a map JSON: grid,
    world, labels, slip), else a generated map of ``--world FILE`` (or the paper's) with
    ``--size`` and ``--map-seed``; ``--slip`` overrides. ValueError, one line, for anything
    wrong."""
    from server.learning.mapgen import MAX_SIZE, MIN_SIZE
    from server.learning.world import World

    def read(path: str, what: str):
        try:
            return json.loads(Path(path).read_text())
        except OSError as exc:
            raise ValueError(f"can't read the {what} file {path}: {exc.strerror}") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"the {what} file {path} is not JSON ({exc})") from None

    if args.map:
        body = read(args.map, "map")
        if isinstance(body, dict) and isinstance(body.get("minigrid"), dict):
            return _minigrid_request(body, args)
        if not isinstance(body, dict) or not isinstance(body.get("grid"), list) or not body["grid"]:
            raise ValueError(f"the map file {args.map} needs a \"grid\" (rows of object ids)")
        body = {k: body[k] for k in ("grid", "world", "labels", "slip") if k in body}
        if args.world:
            body["world"] = read(args.world, "world")
    else:
        h, w = args.size
        if not (MIN_SIZE <= h <= MAX_SIZE and MIN_SIZE <= w <= MAX_SIZE):
            raise ValueError(f"--size must be {MIN_SIZE}..{MAX_SIZE} a side, got {h}x{w}")
        body = {"generate": {"height": h, "width": w, "seed": args.map_seed}}
        if args.world:
            body["world"] = read(args.world, "world")
    if args.slip is not None:
        if not 0.0 <= args.slip < 1.0:
            raise ValueError(f"--slip must be in [0, 1), got {args.slip}")
        body["slip"] = args.slip
    try:
        world = World.from_json(body.get("world"))
    except ValueError as exc:
        raise ValueError(f"the world: {exc}") from None
    return body, world


def _minigrid_request(body: dict, args: argparse.Namespace):
    """A map file ``{"minigrid": {"env_id", "seed", "regions_by"?}, "slip"?}``: the body as
    it is, and the world of that environment's map (the optional ``minigrid`` extra)."""
    from server.learning.minigrid_maps import MiniGridUnavailable, minigrid_map

    body = {k: body[k] for k in ("minigrid", "slip") if k in body}
    if args.slip is not None:
        body["slip"] = args.slip
    mg = body["minigrid"]
    try:
        world = minigrid_map(mg.get("env_id"), mg.get("seed", 0),
                             mg.get("regions_by", "type")).world
    except MiniGridUnavailable as exc:
        raise ValueError(str(exc)) from None
    return body, world


def _effort_text(e: dict) -> str:
    def n(k: int, word: str) -> str:
        return f"{k} {word}{'' if k == 1 else 's'}"

    return (f"{n(e['answers'], 'answer')}, {n(e['demonstrations'], 'demonstration')}, "
            f"{n(e['actions'], 'action')}, ~{e['minutes_estimate']:g} min for a person")


# -- oracle ----------------------------------------------------------------------------------------
def cmd_oracle(args: argparse.Namespace) -> int:
    from server.learning.dfa import DFAFormatError, load_task

    from .api import AtigClient
    from .oracle import ScriptedOracle

    try:
        task = load_task(args.task)
    except DFAFormatError as exc:
        console.print(f"[red]{exc}[/]")
        return 2
    client = AtigClient(args.url, args.token, retry_for=args.retry_for, demonstrator=args.name)

    def show(kind, word, accepted) -> None:
        console.print(f"{kind} {list(word) if word is not None else ''} -> {accepted}")

    status = ScriptedOracle(client, args.job, task, seed=args.seed, noise=args.noise,
                            on_answer=None if args.quiet else show).run()
    console.print(f"job {args.job}: {status}")
    return 0 if status == JobStatus.SUCCEEDED else 1


# -- jobs ------------------------------------------------------------------------------------------
def _client(args):
    from .api import AtigClient

    token = args.token or os.environ.get("ATIG_TOKEN") or os.environ.get("ATIG_ADMIN_TOKEN")
    if not token:
        console.print("[red]give --token or set ATIG_TOKEN[/]")
        raise SystemExit(2)
    return AtigClient(args.url, token)


def cmd_jobs(args: argparse.Namespace) -> int:
    client = _client(args)
    if args.action is None:
        t = Table(title="jobs")
        for col in ("id", "method", "status", "phase", "iter", "success", "questions", "effort"):
            t.add_column(col)
        colours = {JobStatus.SUCCEEDED: "green", JobStatus.FAILED: "red", JobStatus.CANCELLED: "yellow"}
        page = client.jobs_page(args.status, limit=args.limit, cursor=args.cursor)
        for j in page["jobs"]:
            sr = j["success_ratio"]
            st = j["status"]
            t.add_row(j["id"], j["method"], f"[{colours.get(st, 'default')}]{st}[/]",
                      j.get("error") or j["phase"], str(j["iteration"]),
                      "-" if sr is None else f"{sr:.3f}",
                      f"{j['questions_answered']}/{j['questions_asked']}",
                      _effort_text(j["effort"]))
        console.print(t)
        if page["next_cursor"]:
            console.print(f"older jobs: atig jobs --cursor {page['next_cursor']}"
                          + "".join(f" --status {st}" for st in args.status or ())
                          + f" --limit {args.limit}")
        return 0
    if not args.job_id:
        console.print("[red]give a job id[/]")
        return 2
    if args.action == "delete":
        from .api import ApiError

        try:
            client.delete_job(args.job_id)
        except ApiError as exc:
            console.print(f"[red]{exc}[/]")
            return 1
        console.print(f"job {args.job_id} deleted")
        return 0
    if args.action == "show":
        console.print_json(json.dumps(client.job(args.job_id)))
        return 0
    for ev_id, kind, data in client.events(args.job_id):
        console.print(f"[dim]{ev_id}[/] [bold]{kind}[/] {data}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .api import ApiError

    client = _client(args)
    try:
        out = client.export(args.job_id, args.directory)
    except ApiError as exc:
        console.print(f"[red]{exc}[/]")
        return 1
    console.print(f"bundle of job {args.job_id}: {out / 'card.json'}, {out / 'reward.safetensors'}")
    return 0


# -- reproduce -------------------------------------------------------------------------------------
def cmd_reproduce(args: argparse.Namespace) -> int:
    try:
        from experiments import reproduce
    except ImportError:  # pragma: no cover
        console.print("[red]reproduce is not available[/]")
        return 2
    return reproduce.main(args)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="atig", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("serve", help="run the server")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--database-url", default=None,
                   help="SQLAlchemy URL (default: ATIG_DATABASE_URL, else a SQLite file)")
    p.add_argument("--log-level", default="info")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("worker", help="run job steps from the queue (PostgreSQL; with "
                       "ATIG_EXECUTOR=procrastinate servers)")
    p.add_argument("--database-url", default=None,
                   help="SQLAlchemy URL of the PostgreSQL database (default: ATIG_DATABASE_URL)")
    p.add_argument("--name", default=None, help="the worker's name in logs (default host-pid)")
    p.add_argument("--concurrency", type=int, default=1,
                   help="job steps this process runs at once (each with --threads torch "
                        "threads: concurrency x threads should not exceed the cores it has)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per step (default: ATIG_TORCH_THREADS, else 1)")
    p.add_argument("--log-level", default="info")
    p.set_defaults(func=cmd_worker)

    p = sub.add_parser("run", help="the main job, embedded: server, job and scripted oracle")
    p.add_argument("--task", default="task3", help="task1, task2, task3 or a task file")
    p.add_argument("--map-seed", type=int, default=0)
    p.add_argument("--size", type=int, nargs=2, default=(16, 16), metavar=("H", "W"))
    p.add_argument("--map", default=None,
                   help="a map file (JSON: grid, and optionally world, labels, slip)")
    p.add_argument("--world", default=None,
                   help="a world file (JSON): generate a map of that world (--size, --map-seed)")
    p.add_argument("--slip", type=float, default=None, help="chance that a move slips")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--demos", type=int, default=None,
                   help="demonstrations per positive word (default: the service's, none)")
    p.add_argument("--noise", type=float, default=0.0,
                   help="chance that the scripted demonstrator slips on an answer")
    p.add_argument("--max-steps", type=int, default=0, help="gradient step budget per iteration")
    p.add_argument("--method", choices=("atig-dirl", "irl"), default="atig-dirl",
                   help="irl: IRL alone, the reward learned for the task given (no inference)")
    p.add_argument("--out", default="runs", help="where the run's database and report go")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("oracle", help="the scripted demonstrator for a running job")
    p.add_argument("--url", required=True)
    p.add_argument("--token", required=True)
    p.add_argument("--job", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name", default=None, help="demonstrator name (one open lease each)")
    p.add_argument("--retry-for", type=float, default=120.0,
                   help="seconds to keep retrying while the server is away")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--noise", type=float, default=0.0,
                   help="chance of a slipped answer (a stand-in for a person's mistakes)")
    p.set_defaults(func=cmd_oracle)

    p = sub.add_parser("jobs", help="monitor jobs over REST")
    p.add_argument("action", nargs="?", choices=["show", "watch", "delete"],
                   help="none: one page of the job list; delete: a finished or cancelled job")
    p.add_argument("job_id", nargs="?")
    p.add_argument("--status", action="append", choices=[str(x) for x in JobStatus],
                   help="list only jobs in this status (repeat for several)")
    p.add_argument("--limit", type=int, default=20, help="jobs per page")
    p.add_argument("--cursor", default=None, help="the page after this one (as printed)")
    p.add_argument("--url", default=os.environ.get("ATIG_URL", "http://127.0.0.1:8000"))
    p.add_argument("--token", default=None, help="admin or demonstrator token (or ATIG_TOKEN)")
    p.set_defaults(func=cmd_jobs)

    p = sub.add_parser("export", help="write a job's reward bundle (safetensors + JSON card)")
    p.add_argument("job_id")
    p.add_argument("directory")
    p.add_argument("--url", default=os.environ.get("ATIG_URL", "http://127.0.0.1:8000"))
    p.add_argument("--token", default=None, help="admin or demonstrator token (or ATIG_TOKEN)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("reproduce", help="the paper's table: 3 tasks x 3 methods x unseen maps")
    try:  # the options only: the experiment (and torch) is imported when it runs
        from experiments.reproduce_args import add_arguments
    except ImportError:  # pragma: no cover
        pass
    else:
        add_arguments(p)
    p.set_defaults(func=cmd_reproduce)

    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
