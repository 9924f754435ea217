"""JSON from outside (commands, model files, replies, plant requests), decoded strictly.

:func:`json.loads` keeps the last of two equal keys, so ``{"type": "status", "type": "arm"}``
is an ``arm`` to the parser and could be a ``status`` to whoever reads the text first (a log,
a proxy, a person). Every object here must name each key once.
"""

from __future__ import annotations

import json
from typing import Any

__all__ = ["DuplicateKeyError", "loads", "unique_keys"]


class DuplicateKeyError(ValueError):
    """A key given twice in one JSON object; ``key`` is the key."""

    def __init__(self, key: str) -> None:
        shown = repr(key) if len(key) <= 80 else f"{key[:80]!r}... ({len(key)} characters)"
        super().__init__(f"duplicate key {shown} in a JSON object; each key may appear once")
        self.key = key


def unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``object_pairs_hook`` for :func:`json.loads`: the object as a dict, each key once.

    Raises
    ------
    DuplicateKeyError
        Naming the first key that appears twice (cut to 80 characters).
    """
    out: dict[str, Any] = {}
    for name, value in pairs:
        if name in out:
            raise DuplicateKeyError(name)
        out[name] = value
    return out


def loads(text: str | bytes, **kwargs: Any) -> Any:
    """:func:`json.loads` refusing duplicate keys (``kwargs`` as for :func:`json.loads`).

    Raises
    ------
    json.JSONDecodeError
        Not JSON.
    DuplicateKeyError
        A key repeated within one object (a :class:`ValueError`).

    Examples
    --------
    >>> loads('{"a": 1}')
    {'a': 1}
    >>> loads('{"type": "status", "type": "arm"}')
    Traceback (most recent call last):
    ...
    piezo_hil.strictjson.DuplicateKeyError: duplicate key 'type' in a JSON object; each key may appear once
    """
    return json.loads(text, object_pairs_hook=unique_keys, **kwargs)
