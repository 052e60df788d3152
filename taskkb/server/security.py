"""Who may do what: the token, compared in constant time.

* writes (ingest, remove) need the token; a server started without one refuses every write
  (403) and says how to allow them;
* reads are open, unless the server was started with ``--token-reads``;
* the token comes as ``Authorization: Bearer <token>`` or ``X-Taskkb-Token: <token>``.
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass

from taskkb.errors import TaskKBError

TOKEN_ENV = "TASKKB_TOKEN"
MIN_TOKEN_CHARS = 16


class AuthError(Exception):
    """A refused request: ``status`` 401 (no or wrong token) or 403 (not allowed at all)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass(frozen=True)
class Access:
    """The server's access rules."""

    token: str | None = None
    token_reads: bool = False

    def __post_init__(self) -> None:
        if self.token is not None and len(self.token) < MIN_TOKEN_CHARS:
            raise TaskKBError(f"the token must have at least {MIN_TOKEN_CHARS} characters "
                              "(e.g. python -c 'import secrets; print(secrets.token_urlsafe())')")
        if self.token_reads and self.token is None:
            raise TaskKBError(f"--token-reads needs a token: --token or ${TOKEN_ENV}")

    def _given(self, headers: dict[str, str] | object) -> str | None:
        get = headers.get  # type: ignore[attr-defined]
        auth = get("authorization")
        if auth:
            scheme, _, value = auth.partition(" ")
            if scheme.lower() == "bearer" and value.strip():
                return value.strip()
        alt = get("x-taskkb-token")
        return alt.strip() if alt else None

    def _matches(self, given: str | None) -> bool:
        if given is None or self.token is None:
            return False
        return hmac.compare_digest(given.encode("utf-8"), self.token.encode("utf-8"))

    def check_read(self, headers: object) -> None:
        """Raise :class:`AuthError` unless the request may read."""
        if self.token_reads and not self._matches(self._given(headers)):
            raise AuthError(401, "this server needs the token for reads too: send "
                                 "'Authorization: Bearer <token>'")

    def check_write(self, headers: object) -> None:
        """Raise :class:`AuthError` unless the request may write."""
        if self.token is None:
            raise AuthError(403, "writes are disabled on this server: start 'taskkb serve' "
                                 f"with --token or ${TOKEN_ENV} to allow them")
        given = self._given(headers)
        if given is None:
            raise AuthError(401, "a write needs the token: send 'Authorization: Bearer "
                                 "<token>'")
        if not self._matches(given):
            raise AuthError(401, "wrong token")
