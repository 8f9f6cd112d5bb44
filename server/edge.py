"""What every request meets at the HTTP edge: the largest body its route accepts and the
security headers its answer carries. The app's ``Edge`` middleware applies both to every
route. Plain functions of the path, with no web framework imported.
"""

from __future__ import annotations

from server.limits import BODY_LIMITS, DEFAULT_BODY_LIMIT

Headers = tuple[tuple[bytes, bytes], ...]

#: The pages load only their own files: no CDN, no inline script.
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)
#: The API documentation: Swagger UI from the swagger-ui-bundle package; it sets inline styles.
DOCS_CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)
#: API answers are data, never a document to render.
API_CONTENT_SECURITY_POLICY = "default-src 'none'; frame-ancestors 'none'"


def _headers(policy: str, *, api: bool = False) -> Headers:
    headers = (
        (b"content-security-policy", policy.encode()),
        (b"x-content-type-options", b"nosniff"),
        (b"referrer-policy", b"no-referrer"),
    )
    # API answers change with every request: no cache keeps one
    return (*headers, (b"cache-control", b"no-store")) if api else headers


# Built once: the edge asks for them on every request.
_PAGE_HEADERS = _headers(CONTENT_SECURITY_POLICY)
_DOCS_HEADERS = _headers(DOCS_CONTENT_SECURITY_POLICY)
_SCHEMA_HEADERS = _headers(API_CONTENT_SECURITY_POLICY)
_API_HEADERS = _headers(API_CONTENT_SECURITY_POLICY, api=True)


def security_headers(path: str) -> Headers:
    """Content-Security-Policy, nosniff and no referrer on pages, docs and API answers; no
    caching of API answers. Nothing for other paths (a 404 elsewhere)."""
    if path.startswith(("/s/", "/admin", "/static/")) or path == "/":
        return _PAGE_HEADERS
    if path.startswith("/docs"):
        return _DOCS_HEADERS
    if path.startswith("/api/"):
        return _API_HEADERS
    return _SCHEMA_HEADERS if path == "/openapi.json" else ()


def body_limit(path: str) -> int:
    """The largest request body (bytes) the route family of ``path`` accepts."""
    for prefix, limit in BODY_LIMITS:  # a plain loop (every request): not next() over a generator
        if path.startswith(prefix):
            return limit
    return DEFAULT_BODY_LIMIT


def declared_fits(declared: bytes | None, limit: int) -> bool:
    """Whether a declared ``Content-Length`` (None: not declared) is a number within ``limit``."""
    return declared is None or (declared.isdigit() and int(declared) <= limit)


def too_large_message(limit: int) -> str:
    return f"the request body is larger than this route accepts ({limit} bytes)"
