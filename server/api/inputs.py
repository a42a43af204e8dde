"""Text that no database stores: NUL (PostgreSQL refuses it in every text column, SQLite
would keep it and give it back cut short) and lone UTF-16 surrogates (no UTF-8 encodes
them), in a query string, a path, a bearer token or anywhere in a JSON body; and JSON that
nests deeper than any request needs (Python's parser would overflow its stack on it). The
request gate (:mod:`.limits`) refuses them, 422 and 400, before a route sees them, so that
both databases answer alike and no route has to think of it."""

from __future__ import annotations

import json
from typing import Any

#: the deepest JSON body any route takes (an answer is four levels deep)
MAX_JSON_DEPTH = 32
#: what the refusals say
NUL_DETAIL = "text may not contain NUL characters or unpaired surrogates"


def unstorable(text: str) -> bool:
    """Whether ``text`` holds a NUL or a lone surrogate."""
    if "\x00" in text:
        return True
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return True
    return False


def query_refusal(query_string: bytes, path: str) -> str | None:
    """Why the request's query or path can't be taken (None: it can): ``%00`` decodes to NUL
    (a percent-encoded surrogate decodes to U+FFFD, which is harmless)."""
    if b"\x00" in query_string or b"%00" in query_string or "\x00" in path:
        return f"the query or path: {NUL_DETAIL}"
    return None


def body_refusal(body: bytes, content_type: bytes | None) -> tuple[int, str] | None:
    """Why a request body can't be taken, as (status, detail), or None. A JSON body is parsed
    only where it could hold what is refused: an escape (``\\u``: NUL and surrogates can
    only be written so in valid JSON) or more brackets than :data:`MAX_JSON_DEPTH`. A body
    that isn't JSON is left to the route (it answers 422) unless it is too deep to parse."""
    kind = (content_type or b"").split(b";", 1)[0].strip().lower()
    if kind and not (kind == b"application/json" or kind.endswith(b"+json")):
        if b"\x00" in body or b"%00" in body:  # a form (a page's release beacon)
            return 422, f"the body: {NUL_DETAIL}"
        return None
    if b"\\u" not in body and body.count(b"[") + body.count(b"{") <= MAX_JSON_DEPTH:
        return None
    try:
        data = json.loads(body)
    except RecursionError:
        return 400, f"the JSON body nests deeper than {MAX_JSON_DEPTH} levels"
    except ValueError:
        return None  # not JSON: the route says so
    return _walk(data)


def _walk(data: Any) -> tuple[int, str] | None:
    """The first string (value or key) that can't be stored, named by where it is
    (``maps.0``), or a nesting past :data:`MAX_JSON_DEPTH`."""
    stack: list[tuple[Any, tuple[str, ...]]] = [(data, ())]
    while stack:
        value, where = stack.pop()
        if isinstance(value, str):
            if unstorable(value):
                return 422, f"the body's {_named(where)}: {NUL_DETAIL}"
        elif isinstance(value, dict | list):
            if len(where) >= MAX_JSON_DEPTH:
                return 400, f"the JSON body nests deeper than {MAX_JSON_DEPTH} levels"
            items = value.items() if isinstance(value, dict) else enumerate(value)
            for k, v in items:
                if isinstance(k, str) and unstorable(k):
                    return 422, f"a key in the body's {_named(where)}: {NUL_DETAIL}"
                stack.append((v, (*where, str(k))))
    return None


def _named(where: tuple[str, ...]) -> str:
    return ".".join(where) if where else "top level"
