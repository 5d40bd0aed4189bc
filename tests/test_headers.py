"""The gateway's header parser gives what Tornado's gives: the same headers, or the same
refusal (``brass_server/headers.py``)."""

from __future__ import annotations

import pytest
import tornado.httputil
from hypothesis import given, settings
from hypothesis import strategies as st

from brass_server import headers

BLOCKS = [
    # http.client, curl and a browser as they send them (after the request line)
    "\r\nHost: 127.0.0.1:8888\r\nAccept-Encoding: identity\r\nContent-Length: 13\r\n"
    "Content-Type: application/json\r\n\r\n",
    "\r\nHost: localhost:8888\r\nUser-Agent: curl/7.88.1\r\nAccept: */*\r\n\r\n",
    "\r\nHost: a\r\nAccept: text/html,application/xhtml+xml;q=0.9\r\nCookie: a=1; b=2\r\n"
    'Accept-Language: en-GB,en;q=0.5\r\nsec-ch-ua: "Chromium";v="120"\r\n\r\n',
    "\nHost: a\nX-Lf-Only: yes\n\n",  # bare LF ends a line too
    "\r\nX-Twice: one\r\nx-twice: two\r\nX-TWICE:three\r\n\r\n",  # one name, three values
    "\r\nX-Empty:\r\nX-Blank:   \t \r\nX-Spaced:  a  b\t\r\n\r\n",
    "\r\nX-Latin: caf\xe9\r\nX-Tab:\ta\tb\r\n\r\n",
    "\r\n!#$%&'*+-.^_`|~09az: token characters\r\n\r\n",
    "",
    "\r\n\r\n",
]

REFUSED = [
    "\r\nHost : a\r\n\r\n",  # a blank before the colon
    "\r\nNo colon here\r\n\r\n",
    "\r\nHost: a\r\n folded: value\r\n\r\n",  # obsolete line folding
    "\r\nX: a\x00b\r\n\r\n",
    "\r\nX: a\x7fb\r\n\r\n",
    "\r\nX: a\rb\r\n\r\n",
    "\r\nX: a\r\r\n\r\n",
    "\r\nX(y): a\r\n\r\n",
    "\r\n: empty name\r\n\r\n",
    "\r\nX: a\r",  # the last piece keeps its CR: no line end came
]


def _outcome(parse, block: str) -> object:
    try:
        return sorted(parse(block).get_all())
    except tornado.httputil.HTTPInputError as exc:
        return ("refused", str(exc))


@pytest.mark.parametrize("block", BLOCKS + REFUSED)
def test_a_block_parses_as_tornado_parses_it(block: str) -> None:
    ours, theirs = _outcome(headers.parse_headers, block), _outcome(headers._tornado_parse, block)
    assert ours == theirs
    assert (block in REFUSED) == (isinstance(theirs, tuple))


def test_the_headers_are_tornados_with_every_value() -> None:
    parsed = headers.parse_headers(BLOCKS[4])
    assert isinstance(parsed, tornado.httputil.HTTPHeaders)
    assert parsed.get("X-Absent") is None and parsed.get("x-absent", "") == ""
    assert parsed.get("x-twice") == "one,two,three"
    assert parsed.get_list("x-twice") == ["one", "two", "three"]
    assert parsed["X-Twice"] == "one,two,three"


_CHARS = st.sampled_from(list('aZ09-_:; \t\r\n\x00\x7f\x80\xe9\xff,="()/@'))


@settings(max_examples=400, deadline=None)
@given(st.lists(st.text(_CHARS, max_size=12), max_size=5))
def test_random_blocks_parse_as_tornado_parses_them(lines: list[str]) -> None:
    block = "\r\n" + "".join(f"{line}\r\n" for line in lines) + "\r\n"
    assert _outcome(headers.parse_headers, block) == _outcome(headers._tornado_parse, block)


def test_install_replaces_the_parser_for_requests_but_not_for_multipart() -> None:
    headers.install()
    headers.install()  # idempotent
    assert tornado.httputil.HTTPHeaders.parse("X: caf\xe9\r\n")["X"] == "caf\xe9"
    # multipart part headers are UTF-8, not bytes: Tornado's own rules for those
    part = tornado.httputil.HTTPHeaders.parse(
        'Content-Disposition: form-data; name="f"; filename="\u65e5.txt"\r\n',
        _chars_are_bytes=False,
    )
    assert "\u65e5" in part["Content-Disposition"]
    assert tornado.httputil._normalize_header("content-TYPE") == "Content-Type"
