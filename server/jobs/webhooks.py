"""Webhooks: signed, timestamped POSTs of a job's events, sent by the executor.

An event a webhook hears of is stored as pending deliveries with the event
(:mod:`server.jobs.outbox`); a :class:`WebhookDeliverer` runs beside each executor (the
in-process runner of ``atig serve``, or every ``atig worker``), claims the deliveries that
are due and POSTs them — never a request handler. Each attempt:

- is signed: ``X-Atig-Signature: t=<unix seconds>,v1=<hex HMAC-SHA256 of "<t>.<body>">``
  under the server's webhook secret (:func:`sign`, :func:`verify`);
- resolves the URL's host and refuses a loopback, private, link-local or other non-global
  address unless ``webhook_allow_private`` is set, then connects to the address it checked
  (a name that resolves elsewhere a moment later is never reached); redirects are not
  followed, proxies from the environment are not used;
- ends after ``webhook_timeout_seconds`` in all (a receiver that hangs holds nothing but
  its own delivery), and reads no response body;
- counts as delivered on a 2xx; otherwise it is tried again after
  ``webhook_backoff_seconds * 2**(n-1)``, up to ``webhook_max_attempts`` in all (a refused
  address is not retried).

A claimed attempt pushes the delivery's due time past its timeout, so a process killed
mid-attempt leaves it to be tried again by any executor; two executors never send one
attempt twice (the claim is a conditional UPDATE on the attempt count).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import hashlib
import hmac
import ipaddress
import json
import logging
import re
import secrets
import socket
import time
from dataclasses import dataclass

import httpx
from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError

from ..db.models import Secret, WebhookDelivery, utcnow
from ..db.session import Database
from ..errors import Invalid
from ..settings import Settings

log = logging.getLogger("atig.webhooks")
SIGNATURE_HEADER = "X-Atig-Signature"
SECRET_NAME = "webhook_secret"
#: a job may name this many URLs (the server's own come on top)
MAX_URLS = 5
MAX_URL_LENGTH = 2048
#: what a webhook URL looks like: http(s), a host name or IPv4 address, a port, the rest
#: (no spaces or control characters, which no HTTP client sends)
URL_PATTERN = r"^https?://[A-Za-z0-9._-]+(:[0-9]{1,5})?([/?][^\s\x00-\x1F\x7F]*)?$"
#: a claimed attempt stays claimed this long past its timeout
CLAIM_GRACE = dt.timedelta(seconds=30)
MAX_BACKOFF_SECONDS = 3600.0
#: deliveries one process has in flight at once
IN_FLIGHT = 8
#: how old a signature :func:`verify` accepts by default
TOLERANCE_SECONDS = 300
OUTCOMES = ("pending", "delivered", "failed")


# -- signing ---------------------------------------------------------------------------------
def sign(secret: str, timestamp: int, body: bytes) -> str:
    """The ``X-Atig-Signature`` value of ``body`` sent at ``timestamp``."""
    mac = hmac.new(secret.encode(), str(timestamp).encode() + b"." + body, hashlib.sha256)
    return f"t={timestamp},v1={mac.hexdigest()}"


def verify(secret: str, header: str, body: bytes, tolerance: float = TOLERANCE_SECONDS,
           now: float | None = None) -> bool:
    """Whether ``header`` signs ``body`` under ``secret`` and is at most ``tolerance`` s old."""
    parts = dict(p.split("=", 1) for p in header.split(",") if "=" in p)
    try:
        t = int(parts["t"])
    except (KeyError, ValueError):
        return False
    if abs((time.time() if now is None else now) - t) > tolerance:
        return False
    want = sign(secret, t, body).split("v1=", 1)[1]
    return hmac.compare_digest(want, parts.get("v1", ""))


def ensure_secret(db: Database, configured: str | None) -> str:
    """The signing secret: ``configured``, else the one stored (generated at first use)."""
    if configured:
        return configured
    with db.session() as s:
        row = s.get(Secret, SECRET_NAME)
        if row is not None:
            return row.value
    value = secrets.token_urlsafe(32)
    try:
        with db.session() as s:
            s.add(Secret(name=SECRET_NAME, value=value))
    except IntegrityError:  # another process stored one first: that one
        with db.session() as s:
            return s.get(Secret, SECRET_NAME).value
    log.warning("generated the webhook signing secret (stored in the database; set "
                "ATIG_WEBHOOK_SECRET to choose it): %s", value)
    return value


# -- URLs and addresses ----------------------------------------------------------------------
def check_url(url: str) -> str:
    """``url`` if a webhook may be sent there (http or https, with a host); Invalid otherwise.
    The address is checked at each delivery, on what the host resolves to then."""
    if len(url) > MAX_URL_LENGTH or not re.match(URL_PATTERN, url):
        raise Invalid(f"a webhook URL is http:// or https://, a host and at most "
                      f"{MAX_URL_LENGTH} characters (got {url[:100]!r})")
    try:
        parsed = httpx.URL(url)
    except (httpx.InvalidURL, TypeError):
        raise Invalid(f"not a URL: {url[:100]!r}") from None
    if parsed.scheme not in ("http", "https") or not parsed.host:
        raise Invalid(f"a webhook URL must be http:// or https:// with a host (got {url[:100]!r})")
    return url


def job_webhooks(own: list[str] | None, server_wide: list[str]) -> list[str] | None:
    """A new job's webhook URLs: its own (checked) and the server's, each once; None: none."""
    own = own or []
    if len(own) > MAX_URLS:
        raise Invalid(f"a job may name at most {MAX_URLS} webhooks")
    urls = list(dict.fromkeys(check_url(u) for u in [*own, *server_wide]))
    return urls or None


class Refused(Exception):
    """The URL's host resolves to an address webhooks may not reach."""


def refusal(address: str) -> str | None:
    """Why a webhook may not reach ``address`` (None: it may: a global unicast address)."""
    ip = ipaddress.ip_address(address.split("%", 1)[0])
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    for attr, what in (("is_unspecified", "unspecified"), ("is_loopback", "loopback"),
                       ("is_link_local", "link-local"), ("is_multicast", "multicast"),
                       ("is_private", "private"), ("is_reserved", "reserved")):
        if getattr(ip, attr):
            return f"{address} is a {what} address"
    return None if ip.is_global else f"{address} is not a global address"


async def resolve(host: str, port: int, allow_private: bool) -> str:
    """The address to connect to for ``host``: the first it resolves to, after every one
    it resolves to was checked (Refused if any may not be reached)."""
    infos = await asyncio.get_running_loop().getaddrinfo(host, port, type=socket.SOCK_STREAM)
    addresses = list(dict.fromkeys(str(info[4][0]) for info in infos))
    if not addresses:
        raise Refused(f"{host} resolves to no address")
    if not allow_private:
        for address in addresses:
            if (why := refusal(address)) is not None:
                raise Refused(f"refused: {host} resolves to {why} "
                              "(ATIG_WEBHOOK_ALLOW_PRIVATE allows it)")
    return addresses[0]


# -- delivering ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Claimed:
    id: str
    url: str
    event: str
    body: str
    attempt: int


class WebhookDeliverer:
    """Delivers the webhook deliveries that are due, up to :data:`IN_FLIGHT` at once, from
    an asyncio task of the executor's process (started and stopped with the executor)."""

    def __init__(self, db: Database, settings: Settings) -> None:
        self.db = db
        self.settings = settings
        self.timeout = settings.webhook_timeout_seconds
        self.secret = ""
        self.client: httpx.AsyncClient | None = None
        self._task: asyncio.Task | None = None
        self._inflight: set[asyncio.Task] = set()

    async def start(self) -> None:
        self.secret = await asyncio.to_thread(ensure_secret, self.db, self.settings.webhook_secret)
        self.client = httpx.AsyncClient(timeout=self.timeout, follow_redirects=False,
                                        trust_env=False, headers={"User-Agent": "atig-webhooks"})
        self._task = asyncio.create_task(self._run(), name="atig-webhooks")

    async def stop(self) -> None:
        tasks = [t for t in (self._task, *self._inflight) if t is not None]
        for t in tasks:  # an attempt cut short is tried again once its claim runs out
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if self.client is not None:
            await self.client.aclose()

    async def _run(self) -> None:
        while True:
            free = IN_FLIGHT - len(self._inflight)
            if free > 0:
                try:
                    claimed = await asyncio.to_thread(self.claim, free)
                except Exception:  # the database, most likely: look again in a moment
                    log.exception("looking for webhook deliveries failed")
                    claimed = []
                for c in claimed:
                    task = asyncio.create_task(self.deliver(c), name=f"webhook-{c.id}")
                    self._inflight.add(task)
                    task.add_done_callback(self._inflight.discard)
            await asyncio.sleep(self.settings.webhook_poll_seconds)

    def claim(self, limit: int) -> list[Claimed]:
        """Up to ``limit`` due deliveries, each claimed for one attempt by this process."""
        now = utcnow()
        hold = now + dt.timedelta(seconds=self.timeout) + CLAIM_GRACE
        W = WebhookDelivery
        with self.db.session() as s:
            due = s.execute(select(W.id, W.url, W.event, W.body, W.attempts)
                            .where(W.status == "pending", W.next_attempt_at <= now)
                            .order_by(W.next_attempt_at, W.id).limit(limit)).all()
            claimed = []
            for d in due:
                if s.execute(update(W).where(W.id == d.id, W.status == "pending",
                                             W.attempts == d.attempts)
                             .values(attempts=d.attempts + 1, next_attempt_at=hold)
                             .execution_options(synchronize_session=False)).rowcount == 1:
                    claimed.append(Claimed(d.id, d.url, d.event, d.body, d.attempts + 1))
        return claimed

    def _body(self, c: Claimed) -> bytes:
        data = c.body.encode()
        if len(data) <= self.settings.webhook_max_body_bytes:
            return data
        cut = json.loads(c.body) | {"data": None, "truncated": True}  # GET the job for it all
        return json.dumps(cut, separators=(",", ":")).encode()

    async def post(self, url: str, body: bytes, headers: dict[str, str]) -> int:
        """POST ``body`` to ``url`` at the address checked for it; the response's status."""
        assert self.client is not None
        u = httpx.URL(url)
        port = u.port or (443 if u.scheme == "https" else 80)
        address = await resolve(u.host, port, self.settings.webhook_allow_private)
        extensions = {"sni_hostname": u.host} if u.scheme == "https" else {}
        headers = {**headers, "Host": u.netloc.decode("ascii")}
        async with self.client.stream("POST", u.copy_with(host=address), content=body,
                                      headers=headers, extensions=extensions) as r:
            return r.status_code

    async def deliver(self, c: Claimed) -> None:
        """One attempt of ``c``, and what came of it stored."""
        body = self._body(c)
        headers = {"Content-Type": "application/json", "X-Atig-Event": c.event,
                   "X-Atig-Delivery": c.id,
                   SIGNATURE_HEADER: sign(self.secret, int(time.time()), body)}
        started = time.monotonic()
        code: int | None = None
        error: str | None = None
        final = False
        try:
            async with asyncio.timeout(self.timeout):
                code = await self.post(c.url, body, headers)
        except Refused as exc:
            error, final = str(exc), True
        except TimeoutError:
            error = f"no response within {self.timeout:g} s"
        except (httpx.HTTPError, OSError, ValueError) as exc:
            error = f"{type(exc).__name__}: {exc}"[:500]
        ms = round((time.monotonic() - started) * 1000, 1)
        await asyncio.to_thread(self.record, c, code, error, ms, final)

    def record(self, c: Claimed, code: int | None, error: str | None, ms: float,
               final: bool = False) -> None:
        now = utcnow()
        ok = code is not None and 200 <= code < 300
        if code is not None and not ok:
            error = f"the receiver answered {code}"
        entry = {"attempt": c.attempt, "at": now.isoformat(timespec="milliseconds") + "Z",
                 "ms": ms, "status_code": code, "error": error}
        with self.db.session() as s:
            row = s.get(WebhookDelivery, c.id)
            if row is None:  # its job was deleted meanwhile
                return
            row.log = [*(row.log or []), entry]
            row.last_status_code, row.last_error = code, error
            if ok:
                row.status, row.delivered_at = "delivered", now
            elif final or c.attempt >= self.settings.webhook_max_attempts:
                row.status = "failed"
            else:
                wait = min(self.settings.webhook_backoff_seconds * 2 ** (c.attempt - 1),
                           MAX_BACKOFF_SECONDS)
                row.next_attempt_at = now + dt.timedelta(seconds=wait)
        if not ok:
            log.info("webhook %s to %s, attempt %d: %s", c.id, c.url, c.attempt, error)


# -- reading the log -------------------------------------------------------------------------
def delivery_log(db: Database, job_id: str) -> list[WebhookDelivery]:
    """The job's deliveries, oldest first."""
    with db.session() as s:
        rows = list(s.scalars(select(WebhookDelivery).where(WebhookDelivery.job_id == job_id)
                              .order_by(WebhookDelivery.created_at, WebhookDelivery.id)))
        s.expunge_all()
        return rows


def delivery_counts(db: Database) -> dict[str, int]:
    """Deliveries in the log by outcome (for ``GET /metrics``)."""
    with db.session() as s:
        got = dict(s.execute(select(WebhookDelivery.status, func.count())
                             .group_by(WebhookDelivery.status)).all())
    return {k: int(got.get(k, 0)) for k in OUTCOMES}


@contextlib.asynccontextmanager
async def delivering(db: Database, settings: Settings):
    """A :class:`WebhookDeliverer` running for the duration of the block."""
    deliverer = WebhookDeliverer(db, settings)
    await deliverer.start()
    try:
        yield deliverer
    finally:
        await deliverer.stop()
