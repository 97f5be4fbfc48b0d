"""One-line messages for the command line from pydantic's validation errors.

pydantic's ``str(ValidationError)`` is a block that ends each error with "For further
information visit https://errors.pydantic.dev/..."; a user needs the field and the reason.
"""

from __future__ import annotations

from pydantic import ValidationError


def format_validation_error(exc: ValidationError, prefix: str = "") -> str:
    """``field.path: reason`` for every error, joined by "; " (``prefix`` before each path).

    List indices appear as ``[i]``; custom validators' "Value error, " prefix is dropped.
    """
    parts = []
    for error in exc.errors(include_url=False):
        path = prefix
        for loc in error["loc"]:
            if isinstance(loc, int):
                path += f"[{loc}]"
            else:
                path += f".{loc}" if path else str(loc)
        reason = str(error["msg"]).removeprefix("Value error, ")
        parts.append(f"{path}: {reason}" if path else reason)
    return "; ".join(parts)
