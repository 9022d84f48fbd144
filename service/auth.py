"""Bearer tokens with scopes (``infer``, ``read``, ``write``, ``admin``), for REST and gRPC alike.

Write and admin routes always need a token; ``infer`` needs one when the service is configured
so (by default: when it binds to a non-loopback address). Tokens are checked against the store's
hashes; the per-step path caches a positive check for ``token_cache_s`` (1 s) so it costs no
query per step — registry routes always ask the store, so a revocation takes effect at once there
and within that second on the per-step path.

Once a cached check is older than ``token_cache_s``, the next step with that token is answered
from the cache while one background thread asks the store again (stale while revalidate): the
per-step path never waits on the database for a token it knows, so a store that is down or
hangs costs no step. When the store says the token is revoked, the next step gets 401.

**During a store outage** (down or hung) the per-step path keeps accepting a token it checked
within the last ``token_outage_s`` (600 s): inference goes on from loaded policies, and a robot is
not stopped by a database restart. A token never checked before cannot be verified then, and gets
503 (retry), never a 401 (it may be valid). Once the store answers again, every cached token is
asked again at its next use, so a revocation made during the outage takes effect within
``token_cache_s`` of the store's return.
"""

from __future__ import annotations

import hashlib
import logging
import queue
import threading
import time

from fastapi import Request

from policy_store.entities import Token
from policy_store.errors import StoreError, StoreUnavailableError
from policy_store.store import PolicyStore
from service.errors import ForbiddenError, UnauthorizedError, from_store_error

BAD_TOKEN = "a valid bearer token is required"
log = logging.getLogger(__name__)


class Authenticator:
    """Checks ``Authorization: Bearer ...`` headers for a scope."""

    def __init__(self, store: PolicyStore, *, require_infer: bool, cache_s: float = 1.0,
                 outage_s: float = 600.0) -> None:
        self.store, self.require_infer, self.cache_s, self.outage_s = store, require_infer, cache_s, outage_s
        self._cache: dict[str, tuple[Token, float, float]] = {}  # key → (token, fresh until, checked at)
        # One thread asks the store again about stale tokens: a hung store holds it, nothing else.
        self._stale: queue.SimpleQueue[tuple[str, str] | None] = queue.SimpleQueue()
        self._refresher: threading.Thread | None = None
        self._refreshing: set[str] = set()
        self._lock = threading.Lock()

    def _known(self, hit: tuple[Token, float, float] | None, now: float) -> bool:
        """A cached token checked within ``outage_s``: answered without waiting on the store."""
        return hit is not None and now - hit[2] <= self.outage_s

    @staticmethod
    def _secret(header: str | None) -> tuple[str, str] | None:
        """(secret, cache key) of a ``Bearer`` header value; None for anything else."""
        scheme, _, secret = (header or "").partition(" ")
        secret = secret.strip()
        if scheme.lower() != "bearer" or not secret:
            return None
        return secret, hashlib.sha256(secret.encode()).hexdigest()

    def _token(self, header: str, cached: bool) -> Token:
        parsed = self._secret(header)
        if parsed is None:
            raise UnauthorizedError(BAD_TOKEN)
        secret, key = parsed
        hit = self._cache.get(key) if cached else None
        now = time.monotonic()
        if hit is not None and hit[1] > now:
            return hit[0]
        if hit is not None and self._known(hit, now):  # stale: ask again, do not wait
            self._refresh_later(secret, key)
            return hit[0]
        return self._ask_store(secret, key, hit, cached)

    def _ask_store(self, secret: str, key: str, hit: tuple[Token, float, float] | None,
                   cached: bool) -> Token:
        now = time.monotonic()
        try:
            token = self.store.authenticate(secret)
        except StoreUnavailableError as exc:
            if hit is not None and self._known(hit, now):  # known: keeps working
                self._cache[key] = (hit[0], now + self.cache_s, hit[2])  # asked again in cache_s
                return hit[0]
            raise from_store_error(exc) from None  # never seen (or too long ago): 503, retry
        except StoreError as exc:
            raise from_store_error(exc) from None
        if token is None:
            self._cache.pop(key, None)
            raise UnauthorizedError(BAD_TOKEN)
        if cached:
            if len(self._cache) > 10_000:
                self._cache.clear()
            self._cache[key] = (token, now + self.cache_s, now)
        return token

    def _refresh_later(self, secret: str, key: str) -> None:
        """Ask the store about a stale token on the refresh thread, once at a time per token."""
        with self._lock:
            if key in self._refreshing:
                return
            self._refreshing.add(key)
            if self._refresher is None:  # a daemon: one blocked on a hung store never holds exit
                self._refresher = threading.Thread(target=self._refresh_loop, daemon=True,
                                                   name="coexist-token-refresh")
                self._refresher.start()
        self._stale.put((secret, key))

    def _refresh_loop(self) -> None:
        while (item := self._stale.get()) is not None:
            secret, key = item
            try:
                self._ask_store(secret, key, self._cache.get(key), cached=True)
            except UnauthorizedError:
                log.info("a cached infer token is no longer valid; its next step gets 401")
            except Exception as exc:  # the store away: the entry stays, to be asked again
                log.debug("token refresh failed: %s", exc)
            finally:
                with self._lock:
                    self._refreshing.discard(key)

    def close(self) -> None:
        """Let the refresh thread end (not waited for: it may be blocked on a hung store)."""
        self._stale.put(None)

    def answers_without_store(self, header: str | None, scope: str) -> bool:
        """Whether :meth:`check` can answer from what it holds (no query): an open infer scope,
        a malformed header, or a token checked within ``token_outage_s`` (once older than
        ``cache_s``, it is asked again in the background)."""
        if scope == "infer" and not self.require_infer:
            return True
        parsed = self._secret(header)
        if parsed is None:
            return True
        if scope != "infer":  # registry routes always ask the store
            return False
        hit = self._cache.get(parsed[1])
        return self._known(hit, time.monotonic())

    def check(self, header: str | None, scope: str) -> Token | None:
        """The token of an ``Authorization`` header value if it grants ``scope``.

        401 without a valid token, 403 without the scope; None when ``infer`` is open.
        """
        if scope == "infer" and not self.require_infer:
            return None
        token = self._token(header or "", cached=scope == "infer")
        if not token.allows(scope):
            raise ForbiddenError(f"this token lacks the {scope!r} scope")
        return token

    def require(self, request: Request, scope: str) -> Token | None:
        """:meth:`check` for a REST request."""
        return self.check(request.headers.get("authorization"), scope)
