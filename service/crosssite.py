"""Cross-site requests: a web page must not drive the service from a browser.

Without a token every route is open, and a page on any site can make a visitor's browser send
requests to a service it can reach (loopback, the fleet's network). Requests a browser sends
without a CORS preflight are the danger: their answer is unreadable to the page, but their side
effects (a reset, a closed stream, a filled quota) happen. So the policy is:

* a request with an ``Origin`` header is refused (403) unless that origin is on the opt-in
  allow-list (``--allowed-origin``); browsers send ``Origin`` on every cross-origin request but
  simple GETs, and no legitimate client of this API is a page of some other site;
* a request with ``Sec-Fetch-Site: cross-site`` is refused the same way (browsers that send it
  tell a cross-site navigation or form post apart from a same-origin one);
* a body in a CORS-safelisted type (``text/plain``, ``application/x-www-form-urlencoded``,
  ``multipart/form-data``), which a page may send without a preflight, is refused (415) on
  every route that takes a body (``POST``, ``PUT``). A body without ``Content-Type`` stays accepted: ``tritonclient`` sends none, and a
  browser's typeless body is caught by the ``Origin`` rule.

CORS: none by default. With an allow-list, an allowed origin's preflight (``OPTIONS`` with
``Access-Control-Request-Method``) is answered 204 with the methods and headers of this API, and
its answers carry ``Access-Control-Allow-Origin`` for it (no credentials mode: the token goes in
``Authorization``).
"""

from __future__ import annotations

SAFELISTED_TYPES = ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data")
BODY_METHODS = ("POST", "PUT", "PATCH")
METHODS = "GET, HEAD, POST, PUT, DELETE"
REQUEST_HEADERS = "authorization, content-type, inference-header-content-length, ogm-stream"
EXPOSED_HEADERS = "inference-header-content-length, location, retry-after"
PREFLIGHT_MAX_AGE_S = 600


def media_type(content_type: bytes) -> str:
    return content_type.split(b";")[0].strip().decode("latin-1").lower()


class CrossSitePolicy:
    def __init__(self, allowed_origins: tuple[str, ...]) -> None:
        self.allowed = frozenset(o.lower().rstrip("/") for o in allowed_origins)

    def allows(self, origin: bytes | None) -> bool:
        return origin is not None and origin.decode("latin-1").lower() in self.allowed

    def refusal(self, method: str, headers: dict[bytes, bytes]) -> tuple[int, str, str] | None:
        """``(status, message, reason)`` of a refused request, or None."""
        origin = headers.get(b"origin")
        if origin is not None and not self.allows(origin):
            return (403, f"cross-origin request refused: Origin {origin[:100].decode('latin-1')!r} "
                         "is not on this service's allow-list (--allowed-origin); this API "
                         "serves no web page", "cross_site")
        if headers.get(b"sec-fetch-site", b"").lower() == b"cross-site" and origin is None:
            return (403, "cross-site request refused (Sec-Fetch-Site: cross-site)", "cross_site")
        content_type = headers.get(b"content-type")
        if method in BODY_METHODS and content_type is not None \
                and media_type(content_type) in SAFELISTED_TYPES:
            return (415, f"Content-Type {media_type(content_type)!r} is refused (a web page may "
                         "send it cross-site without asking): send application/json, or "
                         "application/octet-stream where the route takes binary (curl -d sends "
                         "form-urlencoded: add -H 'content-type: application/json')",
                    "cross_site_type")
        return None

    def is_preflight(self, method: str, headers: dict[bytes, bytes]) -> bool:
        return (method == "OPTIONS" and b"access-control-request-method" in headers
                and self.allows(headers.get(b"origin")))

    def preflight_headers(self, origin: bytes) -> list[tuple[bytes, bytes]]:
        return [(b"access-control-allow-origin", origin),
                (b"access-control-allow-methods", METHODS.encode()),
                (b"access-control-allow-headers", REQUEST_HEADERS.encode()),
                (b"access-control-max-age", str(PREFLIGHT_MAX_AGE_S).encode()),
                (b"vary", b"origin")]

    def answer_headers(self, origin: bytes | None) -> list[tuple[bytes, bytes]]:
        """Headers an answer to an allowed origin carries (none for other requests)."""
        if not self.allows(origin):
            return []
        return [(b"access-control-allow-origin", origin),  # type: ignore[list-item]
                (b"access-control-expose-headers", EXPOSED_HEADERS.encode()),
                (b"vary", b"origin")]
