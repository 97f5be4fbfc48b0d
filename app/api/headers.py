"""Response header values built from names the service did not choose (camera ids come from
file stems in the calibrations folder): safe to send whatever the name holds."""

from __future__ import annotations

import re
from typing import Literal
from urllib.parse import quote

#: What a quoted-string file name keeps; anything else (quotes, backslashes, ";", CR, LF,
#: other control or non-ASCII characters) becomes "_".
_UNSAFE = re.compile(r"[^A-Za-z0-9 ._()+,=@-]")


def content_disposition(filename: str, kind: Literal["inline", "attachment"] = "inline") -> str:
    """A ``Content-Disposition`` value for ``filename`` (RFC 6266): an ASCII ``filename=``
    with every unsafe character replaced, and the exact name as ``filename*`` in
    percent-encoded UTF-8 (RFC 8187), which clients that know it prefer."""
    plain = _UNSAFE.sub("_", filename).strip() or "download"
    exact = quote(filename, safe="")
    return f"{kind}; filename=\"{plain}\"; filename*=UTF-8''{exact}"
