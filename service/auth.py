"""Principals: named bearer tokens, and who owns which stream.

A token file holds one ``name:token`` line per principal (blank lines and ``#`` comments are
skipped). A file of one line without a colon is the older single-token form, and ``OGM_TOKEN``
too: one principal named :data:`DEFAULT_PRINCIPAL`. With no token at all the service is open and
every request acts as :data:`ANONYMOUS`.

Tokens are checked against every principal with :func:`hmac.compare_digest` and no early exit,
so the time taken does not say how much of a token was right, nor which principal was close.
"""

from __future__ import annotations

import hmac
import re
from dataclasses import dataclass

DEFAULT_PRINCIPAL = "default"
ANONYMOUS = "anonymous"
NAME_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")


class AuthConfigError(ValueError):
    """A token or token file the service refuses to start with; the message says where."""


@dataclass(frozen=True)
class Principal:
    name: str
    token: str = ""

    def __repr__(self) -> str:  # never the token, in logs or tracebacks
        return f"Principal({self.name!r})"


def check_token(token: str, where: str) -> str:
    # A token with surrounding whitespace can never be presented as such in a header (clients and
    # proxies trim it), so it would lock its principal out silently: refuse it at startup.
    if token != token.strip():
        raise AuthConfigError(f"{where}: the token has leading or trailing whitespace; remove it")
    if not token:
        raise AuthConfigError(f"{where}: the token is empty")
    if any(c.isspace() or not c.isprintable() for c in token):
        raise AuthConfigError(f"{where}: the token holds whitespace or control characters")
    return token


def parse_token_file(text: str, where: str) -> tuple[Principal, ...]:
    """Principals from a token file's text (see the module docstring)."""
    lines = [(n, line) for n, line in enumerate(text.splitlines(), 1)
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise AuthConfigError(f"{where}: no token in the file")
    if len(lines) == 1 and ":" not in lines[0][1]:
        return (Principal(DEFAULT_PRINCIPAL, check_token(lines[0][1], f"{where} line {lines[0][0]}")),)
    out: list[Principal] = []
    for n, line in lines:
        name, sep, token = line.partition(":")
        at = f"{where} line {n}"
        if not sep:
            raise AuthConfigError(f"{at}: expected name:token")
        if not NAME_RE.fullmatch(name):
            raise AuthConfigError(f"{at}: principal name {name!r} must be 1-64 of A-Z a-z 0-9 _ . -")
        out.append(Principal(name, check_token(token, f"{at} (principal {name!r})")))
    names = [p.name for p in out]
    if len(set(names)) != len(names):
        raise AuthConfigError(f"{where}: principal names must be unique, got {sorted(names)}")
    if len({p.token for p in out}) != len(out):
        raise AuthConfigError(f"{where}: two principals share a token")
    return tuple(out)


class Authenticator:
    """Maps an ``Authorization`` header value to a principal's name (None: refused)."""

    def __init__(self, principals: tuple[Principal, ...]) -> None:
        self._principals = [(p.name, p.token.encode()) for p in principals]

    @property
    def enabled(self) -> bool:
        return bool(self._principals)

    def principal(self, authorization: bytes | None) -> str | None:
        if not self._principals:
            return ANONYMOUS
        if authorization is None:
            return None
        scheme, _, cred = authorization.partition(b" ")
        if scheme.lower() != b"bearer":
            return None
        cred = cred.strip(b" \t")
        found = None
        for name, token in self._principals:
            if hmac.compare_digest(cred, token) and found is None:
                found = name
        return found
