"""Request and response models. Requests are strict: a 0 is not a boolean, "3" not an int."""

from __future__ import annotations

import datetime as dt
from types import UnionType
from typing import Annotated, Any, Literal, Union, get_args, get_origin

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, computed_field, model_validator

from ..jobs.webhooks import MAX_URL_LENGTH, MAX_URLS, URL_PATTERN
from ..learning.mapgen import MAX_SIZE, MIN_SIZE
from ..learning.params import AtigParams, Method, Solver, TrainingParams
from ..learning.worlds import MAX_OBJECTS, MAX_REGIONS, MOVE_NAMES
from ..vocabulary import JobStatus, Phase, QueryKind, QueryStatus, Reason
from .deps import ID_PATTERN

#: every move a world may have (a demonstration's moves are checked against its map's world)
ActionName = Literal[MOVE_NAMES]  # type: ignore[valid-type]


def _utc(v: dt.datetime) -> dt.datetime:
    return v.replace(tzinfo=dt.UTC) if v.tzinfo is None else v


#: stored naive in UTC; sent with the offset so clients don't read them as local time
UTCDatetime = Annotated[dt.datetime, AfterValidator(_utc)]


def _int_depth(tp: Any) -> int | None:
    """0 for an int annotation, 1 for a list of ints, 2 for a list of lists (Optional and
    Annotated see through); None for anything else."""
    origin = get_origin(tp)
    if origin is Annotated:
        return _int_depth(get_args(tp)[0])
    if tp is int:
        return 0
    if origin in (Union, UnionType):
        depths = {_int_depth(a) for a in get_args(tp) if a is not type(None)}
        return depths.pop() if len(depths) == 1 else None
    if origin is list:
        inner = _int_depth(get_args(tp)[0])
        return None if inner is None else inner + 1
    return None


def _integral(v: Any, depth: int) -> Any:
    """An integral float (JSON's 135.0, an integer to JSON Schema) as an int; else as is."""
    if depth == 0:
        return int(v) if isinstance(v, float) and v.is_integer() and abs(v) <= 2**53 else v
    return [_integral(x, depth - 1) for x in v] if isinstance(v, list) else v


class StrictModel(BaseModel):
    """A request body: strict types ("3" is no int, 0 no bool; 135.0 is JSON's 135), no
    unknown fields, lists checked up to their first error (so a large invalid body costs one
    error per list, not one per item)."""

    model_config = ConfigDict(strict=True, extra="forbid")

    @model_validator(mode="before")
    @classmethod
    def _json_body(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        # one error for all unknown fields, however many (not one error each)
        known = {f.alias or name: f for name, f in cls.model_fields.items()}
        unknown = [k for k in data if k not in known]
        if unknown:
            shown = ", ".join(repr(str(k)[:40]) for k in unknown[:5])
            more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
            raise ValueError(f"unknown field(s) {shown}{more}; the fields are: "
                             f"{', '.join(sorted(known))}")
        out = dict(data)
        for key, f in known.items():
            depth = _int_depth(f.annotation)
            if key in out and depth is not None:
                out[key] = _integral(out[key], depth)
        return out


class ErrorOut(BaseModel):
    """Every error: ``detail`` says what was wrong (a message, a list of field errors, or for a
    demonstration that does not replay, ``{"demonstration", "step", "reason", "message"}``);
    ``code``, where there is one, says why for programs to act on."""

    detail: Any
    code: Reason | None = None


ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorOut, "description": text} for code, text in (
        (400, "malformed request"), (401, "missing or unknown token"),
        (403, "the token does not reach this"), (404, "no such thing"),
        (409, "conflicts with the current state"), (413, "request body over the limit"),
        (422, "invalid input"))
}


#: the same, spelled out as JSON for routes whose success response is not JSON (SSE, SVG)
ERRORS_AS_JSON: dict[int | str, dict[str, Any]] = {
    code: {"description": v["description"], "content": {"application/json": {
        "schema": {"$ref": "#/components/schemas/ErrorOut"}}}} for code, v in ERRORS.items()
}


# -- maps ----------------------------------------------------------------------------------------
class GenerateSpec(StrictModel):
    height: int = Field(16, ge=MIN_SIZE, le=MAX_SIZE)
    width: int = Field(16, ge=MIN_SIZE, le=MAX_SIZE)
    seed: int = Field(0, ge=0, le=2**31 - 1)


Row = Annotated[list[Annotated[int, Field(ge=0, le=MAX_OBJECTS - 1)]],
               Field(min_length=1, max_length=MAX_SIZE, fail_fast=True)]
LabelRow = Annotated[list[Annotated[int, Field(ge=0, le=MAX_REGIONS - 1)] | None],
                     Field(min_length=1, max_length=MAX_SIZE, fail_fast=True)]


def _one_of(*branches: dict[str, Any]) -> dict[str, Any]:
    return {"oneOf": list(branches)}


class MiniGridSpec(StrictModel):
    """A MiniGrid environment's grid after ``reset(seed)`` (the optional ``minigrid`` extra)."""

    env_id: str = Field(min_length=1, max_length=100, examples=["MiniGrid-KeyCorridorS3R3-v0"])
    seed: int = Field(0, ge=0, le=2**31 - 1)
    regions_by: Literal["type", "type_and_colour"] = "type"


class MapCreate(StrictModel):
    """Exactly one of ``generate``, ``grid`` (rows of equal length, each cell an object of
    the map's world by index) and ``minigrid``; ``world`` (default the paper's) and ``labels``
    as DESIGN.md says (checked against each other when the map is made)."""

    model_config = ConfigDict(json_schema_extra=_one_of(
        {"required": ["generate"], "properties": {"generate": {"type": "object"}}},
        {"required": ["grid"], "properties": {"grid": {"type": "array"}}},
        {"required": ["minigrid"], "properties": {"minigrid": {"type": "object"}}}))

    generate: GenerateSpec | None = None
    grid: list[Row] | None = Field(None, min_length=1, max_length=MAX_SIZE, fail_fast=True)
    minigrid: MiniGridSpec | None = Field(None, description=(
        "a MiniGrid map: its world comes from the environment (no 'world' or 'labels')"))
    slip: float = Field(0.0, ge=0.0, lt=1.0)
    world: Literal["paper"] | dict[str, Any] | None = Field(None, description=(
        "the map's world: \"paper\" (the default) or {objects, regions, labelling, moves}"))
    labels: list[LabelRow] | None = Field(None, max_length=MAX_SIZE, fail_fast=True,
                                          description="labels given outright: rows of a "
                                          "region symbol or null, like the grid")

    @model_validator(mode="after")
    def _one_source(self) -> MapCreate:
        if sum(x is not None for x in (self.generate, self.grid, self.minigrid)) != 1:
            raise ValueError("give exactly one of 'generate', 'grid' and 'minigrid'")
        if self.minigrid is not None and (self.world is not None or self.labels is not None):
            raise ValueError("a MiniGrid map takes its world and labels from the environment: "
                             "no 'world' or 'labels' with 'minigrid'")
        if self.grid is not None:
            if not self.grid or not self.grid[0]:
                raise ValueError("'grid' must be a non-empty list of rows")
            w = len(self.grid[0])
            if w > MAX_SIZE or any(len(r) != w for r in self.grid):
                raise ValueError(f"'grid' rows must all have the same length (at most {MAX_SIZE})")
        return self


class MapOut(BaseModel):
    id: str
    height: int
    width: int
    grid: list[list[int]]
    labels: list[list[int | None]]
    objects: list[str]
    regions: list[str]
    slip: float
    seed: int | None = None
    #: the world: objects (name, blocks, colour?), regions (name, object, colour?), labelling,
    #: moves, and its fingerprint
    world: dict[str, Any]


# -- jobs ----------------------------------------------------------------------------------------
_S = AtigParams()
_T = TrainingParams()


class JobParams(StrictModel):
    """A job's parameters. The defaults are the learning core's own (``AtigParams`` and
    ``TrainingParams``): every entry point — this API, the browser form (which reads them
    from ``GET /api/params``), ``atig run`` and the experiments — starts from them."""

    demonstrations_per_word: int = Field(_S.demonstrations_per_word, ge=0, le=50, description=(
        "demonstrations asked with each membership yes (0: a click is the whole answer)"))
    demonstrations_per_request: int = Field(_S.demonstrations_per_request, ge=1, le=50,
                                            description="demonstrations asked per free request")
    max_free_demonstrations: int = Field(_S.max_free_demonstrations, ge=1, le=20)
    demonstration_agreement: float = Field(_S.demonstration_agreement, ge=0.0, le=1.0, description=(
        "no more demonstrations are asked once the policy already takes a new one's actions "
        "with this mean probability"))
    conformance_questions: int = Field(_S.conformance_questions, ge=0, le=1000, description=(
        "before a DFA is final: questions about ways it accepts that no answer covers yet"))
    alternative_query: bool = Field(_S.alternative_query, description=(
        "before a DFA is final, ask the demonstrator for a way of doing the task it misses"))
    max_alternatives: int = Field(_S.max_alternatives, ge=0, le=50)
    extra_states: int = Field(_S.extra_states, ge=0, le=4, description=(
        "without the alternative query: the W-method test covers this many states more"))
    w_method_questions: int = Field(_S.w_method_questions, ge=0, le=5000)
    probe_demonstrations: int = Field(_S.probe_demonstrations, ge=0, le=20, description=(
        "without the alternative query: free demonstrations asked per hypothesis from where "
        "its way is hardest"))
    kappa: float = Field(_S.kappa, ge=0.0, le=1.0,
                         description="a job succeeds only with a final success ratio above it")
    max_iterations: int = Field(_S.max_iterations, ge=1, le=50)
    max_questions: int = Field(_S.max_questions, ge=1, le=100_000,
                               description="the most membership questions a job asks")
    check_rollouts: int = Field(_S.check_rollouts, ge=1, le=5000)
    explore_rollouts: int = Field(_S.explore_rollouts, ge=0, le=5000)
    explore_temperature: float = Field(_S.explore_temperature, gt=0.0, le=100.0)
    max_check_questions: int = Field(_S.max_check_questions, ge=0, le=1000)
    search_questions: int = Field(_S.search_questions, ge=0, le=1000)
    min_demonstrators: int = Field(_S.min_demonstrators, ge=1, le=20, description=(
        "a word's belief rests on votes from at least this many demonstrator tokens (words "
        "decided without asking are exempt); with fewer people answering, the job waits"))
    gamma: float = Field(_T.gamma, gt=0.0, lt=1.0)
    learning_rate: float = Field(_T.learning_rate, gt=0.0, le=1.0)
    max_steps: int = Field(_T.max_steps, ge=1, le=5000)
    min_steps: int = Field(_T.min_steps, ge=0, le=5000)
    eval_every: int = Field(_T.eval_every, ge=1, le=1000)
    epsilon: float = Field(_T.epsilon, ge=0.0, le=1.0)
    rollouts: int = Field(_T.rollouts, ge=10, le=5000)
    horizon: int | None = Field(_T.horizon, ge=1, le=100_000)
    vi_tol: float = Field(_T.vi_tol, gt=0.0, le=1.0)
    solver: Solver = Field(_T.solver, description=(
        "the soft Bellman solver: the same fixed point either way; layered-vi is faster"))
    checkpoint_every: int = Field(_T.checkpoint_every, ge=1, le=1000)
    seed: int = Field(_S.seed, ge=0, le=2**31 - 1,
                      description="seeds the trainer, the conjecture check and the evaluations")


class EffortOut(BaseModel):
    """What the job has cost its demonstrator so far (see ``server.learning.effort``)."""

    answers: int
    demonstrations: int
    actions: int
    minutes_estimate: float


class DemonstrationIn(StrictModel):
    start: list[int] = Field(min_length=2, max_length=2, fail_fast=True)
    actions: list[ActionName] = Field(max_length=100_000, fail_fast=True)


#: recorded demonstrations one request may hand in
MAX_RECORDED = 1000

#: the most characters a job's instructions may hold
MAX_INSTRUCTIONS = 2000


class JobCreate(StrictModel):
    map_id: str = Field(min_length=1, max_length=64, pattern=ID_PATTERN)
    method: Method = "atig-dirl"
    params: JobParams = Field(default_factory=JobParams)
    demonstrations_from: str | None = Field(None, min_length=1, max_length=64, pattern=ID_PATTERN)
    #: method "irl" only: the known task (task-file JSON, symbols by index or region name)
    task: dict[str, Any] | None = Field(None, description=(
        "for method 'irl' (and only for it): the task, as a task file (DFA JSON); its "
        "symbols by index or by the map's region names"))
    #: recorded elsewhere, there before the job asks for any (checked like any other)
    demonstrations: list[DemonstrationIn] = Field(
        default_factory=list, max_length=MAX_RECORDED, fail_fast=True, description=(
            "demonstrations recorded elsewhere, on the job's map: each replayed and checked "
            "like any other; one bad one refuses the job (422 naming it and the step)"))
    #: told of the job's events by signed POSTs (docs/api.md, "Webhooks")
    webhooks: list[Annotated[str, Field(max_length=MAX_URL_LENGTH, pattern=URL_PATTERN)]] = Field(
        default_factory=list, max_length=MAX_URLS)
    #: the creator's words to the demonstrators: what the task is about (the answer page shows it)
    instructions: str | None = Field(None, max_length=MAX_INSTRUCTIONS)


class DemonstratorIn(StrictModel):
    #: who the link is for (letters, digits, spaces and ``.-_@``); issuing it again revokes the old
    name: str = Field(min_length=1, max_length=64, pattern=r"^[\w .@-]*\w[\w .@-]*$")


class DemonstratorOut(BaseModel):
    """A person on a job: a named link, or the job creator's token or the admin once they
    answered; their counts are as of the job's last step."""

    name: str
    #: when the link was issued (None: the job creator's token, the admin)
    issued_at: UTCDatetime | None = None
    answers: int = Field(0, description="membership answers, free demonstrations and "
                         "\"another way?\" answers given")
    demonstrations: int = 0
    error_rate: float | None = Field(None, description=(
        "their estimated chance of a wrong answer (the pooled rate until they have given a "
        "few judged votes); null before they answered"))
    against_belief: int = Field(0, description=(
        "their votes against what the job believes now (its final belief once finished)"))


class DemonstratorIssued(BaseModel):
    name: str
    issued_at: UTCDatetime
    token: str
    answer_url: str


class JobSummary(BaseModel):
    """A job as the job list shows it: everything but its history."""

    id: str
    map_id: str
    method: str
    status: JobStatus
    phase: str
    iteration: int
    success_ratio: float | None
    hypothesis_id: int | None
    questions_asked: int
    questions_answered: int
    effort: EffortOut
    #: a finished job's DFA rests on this (conformance depth, "the demonstrator: no other way")
    confirmed_by: str | None = None
    error: str | None
    params: dict[str, Any]
    demonstrations_from: str | None
    #: the task given outright (method "irl"; task-file JSON, symbols by index)
    task: dict[str, Any] | None = None
    created_at: UTCDatetime
    updated_at: UTCDatetime

    @computed_field  # type: ignore[prop-decorator]
    @property
    def stage(self) -> Phase:
        """The phase for programs: what the job is doing now, and the fields that go with it."""
        return Phase.of(self.status, self.phase)


class JobOut(JobSummary):
    history: list[dict[str, Any]]
    instructions: str | None = None


class JobPage(BaseModel):
    """One page of the job list, newest first; ``next_cursor`` asks for the next (None: the
    last page)."""

    jobs: list[JobSummary]
    next_cursor: str | None


class JobCreated(JobOut):
    demonstrator_token: str
    answer_url: str


# -- queries -------------------------------------------------------------------------------------
class EarlierAnswerOut(BaseModel):
    #: the earlier question's number (``seq``) and its answer
    seq: int
    accepted: bool


class RepeatOut(BaseModel):
    earlier: list[EarlierAnswerOut]
    #: this answer's number among the word's answers (2: the second)
    vote: int
    max_votes: int
    #: answers this word may still be asked for, this one included
    at_most_left: int


class LeaseOut(BaseModel):
    id: str
    #: the query's number within its job (1, 2, ...), in the order the job asked
    seq: int
    kind: QueryKind
    word: list[int] | None
    #: an alternative query names the hypothesis (an id of GET /api/jobs/{id}/hypotheses)
    hypothesis_id: int | None = None
    demonstrations_wanted: int
    #: a free demonstration the learner would like to start here ([row, col]); a suggestion
    start: list[int] | None = None
    lease_expires_at: UTCDatetime
    purpose: str
    reason: str | None = None
    #: a word asked again: the earlier answers to it and how often it may still be asked
    repeat: RepeatOut | None = None


class RecordedIn(StrictModel):
    """Demonstrations recorded elsewhere, handed in in bulk."""

    demonstrations: list[DemonstrationIn] = Field(min_length=1, max_length=MAX_RECORDED,
                                                  fail_fast=True)


class RecordedOut(BaseModel):
    """A batch of recorded demonstrations, stored (all of them: a bad one stores none)."""

    upload_id: int
    demonstrations: int


class AnswerIn(StrictModel):
    accepted: bool
    completed_at: int | None = Field(None, ge=0, le=2**31 - 1)
    demonstrations: list[DemonstrationIn] = Field(default_factory=list, max_length=200,
                                                  fail_fast=True)
    #: a yes to the empty word ("complete before any subgoal") is taken only when confirmed
    confirmed: bool = Field(False, description="true confirms an answer the server asks to "
                            "confirm: a yes to the empty word (the task complete before any "
                            "subgoal, so every word completes it) gets 422 without it")


class AnswerOut(BaseModel):
    query_id: str
    accepted: bool
    completed_at: int | None
    demonstrations: int
    status: Literal[QueryStatus.ANSWERED]


class WithdrawnOut(BaseModel):
    query_id: str
    status: Literal[QueryStatus.WITHDRAWN] = QueryStatus.WITHDRAWN


class QueryOut(BaseModel):
    id: str
    kind: QueryKind
    word: list[int] | None
    status: QueryStatus
    purpose: str
    demonstrations_wanted: int
    lease_holder: str | None
    lease_expires_at: UTCDatetime | None
    accepted: bool | None = None
    #: its number within the job, as the answer page shows it ("Question 16")
    seq: int | None = None
    #: the word needs another person's vote than the caller's (``min_demonstrators``): it is
    #: not offered to them
    needs_someone_else: bool = False
    #: the word needs a vote from someone who has not voted on it (``min_demonstrators``)
    waits_for_another: bool = False


class DescriptionOut(BaseModel):
    """A hypothesis in plain words (``server.learning.describe``): ``ways`` are the listed
    ways of completing the task (region sequences); ``exact`` says whether ``text`` tells
    everything the DFA does."""

    text: str
    ways: list[list[int]]
    exact: bool


class HypothesisOut(BaseModel):
    id: int
    iteration: int
    dfa: dict[str, Any]
    #: the task as this hypothesis has it, in words
    description: DescriptionOut | None = None


class DemonstrationOut(BaseModel):
    id: int
    start: list[int]
    actions: list[str]
    word: list[int]
    #: where it came from: an answer to a query, or an upload (recorded elsewhere)
    source: Literal["answer", "upload"] = "answer"


# -- evaluation ----------------------------------------------------------------------------------
class EvaluationIn(StrictModel):
    """Maps by id, or ``count`` generated ones (``generate`` gives the first seed), or both."""

    model_config = ConfigDict(json_schema_extra={"anyOf": [
        {"required": ["maps"], "properties": {"maps": {"minItems": 1}}},
        {"required": ["generate", "count"],
         "properties": {"generate": {"type": "object"}, "count": {"minimum": 1}}}]})

    maps: list[Annotated[str, Field(min_length=1, max_length=64, pattern=ID_PATTERN)]] = Field(
        default_factory=list, max_length=20, fail_fast=True)
    generate: GenerateSpec | None = None
    count: int = Field(0, ge=0, le=20)
    rollouts: int = Field(200, ge=10, le=5000)

    @model_validator(mode="after")
    def _something(self) -> EvaluationIn:
        if not self.maps and (self.generate is None or self.count == 0):
            raise ValueError("give 'maps' (ids) or 'generate' with a 'count' of maps")
        return self


class EvaluationResult(BaseModel):
    #: the map's id, or ``generated:HxW:seed=N``
    map: str
    success_ratio: float


class EvaluationOut(BaseModel):
    """An evaluation: ``pending`` while a worker (or the server's runner) computes it, then
    ``done`` with ``results`` and ``mean``, ``failed`` with ``error``, or ``cancelled``."""

    id: str
    job_id: str
    status: Literal["pending", "done", "failed", "cancelled"]
    #: what was asked: ``maps``, ``generate``, ``count``, ``rollouts``
    request: dict[str, Any]
    #: which DFA judged success (null until done)
    judged_by: str | None
    #: one per map, in the order asked (null until done)
    results: list[EvaluationResult] | None
    mean: float | None
    error: str | None
    created_at: UTCDatetime
    finished_at: UTCDatetime | None
