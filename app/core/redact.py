"""Secrets kept out of everything a URL reaches: API responses, logs, errors and events.

A camera URL often carries credentials, in its userinfo (``rtsp://admin:secret@cam/…``), in
its query (``?api_key=…``, ``&access_token=…``) or in path parameters
(``/video.cgi;password=…``). `mask_url` is the one masked form of a URL; `mask_text` masks
every URL quoted inside a message.
"""

from __future__ import annotations

import re

MASK = "***"

#: A parameter whose name contains one of these (case-insensitive) holds a secret.
SECRET_WORDS = (
    "pass", "psw", "pwd", "secret", "token", "key", "auth", "cred", "signature", "session",
    "cookie", "ticket", "bearer", "private",
)

# name=value after ``?``, ``&`` or ``;`` (query and path parameters); the value stops at the
# next separator or fragment.
_PARAMETER = re.compile(r"(?P<lead>[?&;])(?P<name>[^=?&;#/]*)=(?P<value>[^?&;#]*)")
_URL_IN_TEXT = re.compile(r"\b[a-zA-Z][a-zA-Z0-9+.-]*://[^\s'\"<>()\[\]]+")


def is_secret_name(name: str) -> bool:
    """Does a parameter called ``name`` carry a secret (``api_key``, ``psw``, ``X-Auth``…)?"""
    lowered = name.lower()
    return any(word in lowered for word in SECRET_WORDS)


def _mask_parameter(match: re.Match[str]) -> str:
    if match["value"] and is_secret_name(match["name"]):
        return f"{match['lead']}{match['name']}={MASK}"
    return match[0]


def mask_url(url: str) -> str:
    """``url`` with every secret replaced by ``***``.

    The userinfo's password goes (``rtsp://admin:***@cam/…``); a userinfo without a password
    goes whole (``https://***@host/…``, often a token); every query or path parameter whose
    name looks like a secret (`is_secret_name`) keeps its name only. A URL without secrets,
    or a plain file path, comes back unchanged.

    The userinfo is taken to end at the last ``@`` before any ``?`` or ``#``, so that a
    password holding ``/`` or ``@`` is masked whole, even where a parser would not see it.
    """
    scheme, sep, rest = url.partition("://")
    if sep:
        head = re.split(r"[?#]", rest, maxsplit=1)[0]
        at = head.rfind("@")
        if at >= 0:
            user, colon, _ = rest[:at].partition(":")
            keep = colon and "/" not in user
            rest = (f"{user}:{MASK}" if keep else MASK) + rest[at:]
        url = f"{scheme}{sep}{rest}"
    return _PARAMETER.sub(_mask_parameter, url)


def mask_text(text: str) -> str:
    """``text`` with every URL in it masked by `mask_url` (for messages that quote a value,
    such as a validation error's input or a decoder's message)."""
    return _URL_IN_TEXT.sub(lambda m: mask_url(m[0]), text)
