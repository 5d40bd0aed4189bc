"""Names of services and datasets: ``namespace/name`` with an optional ``@version``."""

from __future__ import annotations

import re

from brass.errors import InputError

__all__ = ["check_name", "format_ref", "parse_ref"]

_SEGMENT = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}"
_NAME = re.compile(rf"^{_SEGMENT}/{_SEGMENT}$")


def check_name(name: str, field: str = "name") -> str:
    """Return ``name`` if it is ``namespace/name``; otherwise raise naming ``field``."""
    if not _NAME.match(name):
        raise InputError(
            field,
            f"{name!r} is not a valid name: expected 'namespace/name' of letters, digits, "
            "'_', '.' and '-'",
        )
    return name


def is_digits(text: str) -> bool:
    """Whether ``text`` is ASCII digits only (``str.isdigit`` also takes "²" and "٣", which
    ``int`` then refuses or reads)."""
    return text.isascii() and text.isdigit()


def parse_ref(ref: str, field: str = "name") -> tuple[str, int | None]:
    """``'robots/PR2@3'`` -> ``('robots/PR2', 3)``; no version -> ``None`` (the latest)."""
    name, sep, version = ref.partition("@")
    check_name(name, field)
    if not sep:
        return name, None
    if not is_digits(version) or int(version) < 1:
        raise InputError(field, f"{ref!r}: a version is a positive integer, as in {name}@1")
    return name, int(version)


def format_ref(name: str, version: int | None) -> str:
    return name if version is None else f"{name}@{version}"
