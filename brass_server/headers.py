"""Tornado's HTTP/1 request headers, parsed faster with the same result (issue 15).

Tornado 6.5+ checks every header line against its RFC 9110 grammar with a regular expression
that alternates per character, and normalises a header's name (``content-type`` to
``Content-Type``) on every lookup. On our VM that is 40 µs to parse the four headers of a
typical call and ~25 lookups more per call, about 5% of the gateway's CPU per call.

``install()`` (run once by ``serve``) gives ``HTTPHeaders.parse`` one precompiled expression
per line, built from character classes (the same grammar: a token, a colon, optional blanks,
a field value of visible characters, spaces and tabs that neither starts nor ends with a
blank), and memoises the name normalisation (bounded: clients choose names). A block with any
line that expression does not accept goes to Tornado's own parser, so what is refused, and
the error that says why, stay Tornado's. The result is Tornado's ``HTTPHeaders`` either way (a
subclass whose ``get`` is cheaper for an absent name);
``tests/test_headers.py`` checks both parsers agree on valid and invalid blocks.
"""

from __future__ import annotations

import functools
import re
from typing import Any

import tornado.httputil

__all__ = ["RequestHeaders", "install", "parse_headers"]

_TOKEN = r"[!#$%&'*+\-.^_`|~0-9A-Za-z]+"
_VISIBLE = r"\x21-\x7e\x80-\xff"  # VCHAR and obs-text: the text is latin-1 decoded bytes
_LINE = re.compile(rf"({_TOKEN}):[ \t]*((?:[{_VISIBLE}](?:[{_VISIBLE} \t]*[{_VISIBLE}])?)?)[ \t]*")
_NAMES_KEPT = 1024

#: Tornado's own parser (a classmethod bound to ``HTTPHeaders``), taken before ``install``.
_tornado_parse: Any = tornado.httputil.HTTPHeaders.parse
_installed = False


class RequestHeaders(tornado.httputil.HTTPHeaders):
    """Tornado's headers, but ``get`` of a name that is absent raises no exception inside
    (``Mapping.get`` raises and catches a ``KeyError``): most lookups of a request's headers
    (``Origin``, ``Accept``, ``Expect``, ``Idempotency-Key`` ...) are of absent ones."""

    def get(self, name: str, default: Any = None) -> Any:
        values = self.get_list(name)  # one lookup, where ``in`` and ``[]`` take two
        return ",".join(values) if values else default


def parse_headers(headers: str) -> tornado.httputil.HTTPHeaders:
    """``HTTPHeaders.parse(headers)``, as Tornado's but faster on what it accepts (and as
    ``RequestHeaders``)."""
    found = RequestHeaders()
    seen = set()  # names in lower case: ``name in found`` normalises it in Python
    pieces = headers.split("\n")
    last = len(pieces) - 1
    for i, line in enumerate(pieces):
        if i < last and line.endswith("\r"):  # CRLF or LF ends a line; the rest is as sent
            line = line[:-1]
        if not line:
            continue
        match = _LINE.fullmatch(line)
        if match is None:  # Tornado's to judge: it refuses the block, saying why (or, before
            # 6.6, accepts a folded line)
            return _tornado_parse(headers)
        name, value = match.groups()
        folded = name.lower()
        if folded in seen:
            found.add(name, value)
        else:
            seen.add(folded)
            found[name] = value
    return found


def _parse(cls: type, headers: str, *, _chars_are_bytes: bool = True) -> Any:
    if cls is not tornado.httputil.HTTPHeaders or not _chars_are_bytes:
        return _tornado_parse.__func__(cls, headers, _chars_are_bytes=_chars_are_bytes)
    return parse_headers(headers)


def install() -> None:
    """Make this process's Tornado parse request headers with ``parse_headers`` and memoise
    header name normalisation (where Tornado has ``_normalize_header``: before 6.5 it kept a
    memo of its own). Idempotent."""
    global _installed
    httputil: Any = tornado.httputil
    if not _installed:
        _installed = True
        httputil.HTTPHeaders.parse = classmethod(_parse)
    normalize = getattr(httputil, "_normalize_header", None)
    if normalize is not None and not hasattr(normalize, "cache_info"):
        httputil._normalize_header = functools.lru_cache(_NAMES_KEPT)(normalize)
