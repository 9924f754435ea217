"""Rig names: the one place a name that enters from outside becomes a Zenoh key prefix ``piezo/<rig>``."""

from __future__ import annotations

import re
from typing import Any

__all__ = ["RIG_PATTERN", "rig_problem"]

RIG_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
"""A rig name: 1 to 64 letters, digits, ``_ . -``, starting with a letter or digit. No Zenoh
wildcard or separator (``* $ / ? #``) can appear, so ``piezo/<rig>`` names exactly one rig."""

_RIG = re.compile(RIG_PATTERN)


def rig_problem(rig: Any) -> str | None:
    """Why ``rig`` is not a valid rig name (:data:`RIG_PATTERN`), or None if it is."""
    if isinstance(rig, str) and _RIG.fullmatch(rig):
        return None
    return (f"rig {rig!r} is not a rig name: 1 to 64 letters, digits, '_', '.', '-', starting with a letter "
            "or digit (no Zenoh wildcard or separator such as '*', '$', '/', '?', '#')")
