"""Domain exceptions, one per layer.

Numerics raise :class:`ModelError`; configuration and command validation at the
edges raise :class:`ConfigError` / :class:`CommandError`; drivers raise
:class:`DriverError`; the recorder raises :class:`RecordingError`. The service
layer translates them into replies and faults, so numerics never know who called.

:func:`validation_message` is the one formatter of pydantic errors: every edge (config,
commands, model files, driver options) names the field, the value and the bound with it.
"""

__all__ = ["PiezoHilError", "ModelError", "ConfigError", "CommandError", "DriverError", "RecordingError",
           "validation_message"]


class PiezoHilError(Exception):
    """Base of every error piezo-hil raises on purpose."""


class ModelError(PiezoHilError, ValueError):
    """An invalid model or numeric parameter (PI weights, shaper, dynamics)."""


class ConfigError(PiezoHilError, ValueError):
    """A configuration file or value that fails validation."""


class CommandError(PiezoHilError, ValueError):
    """A remote command that fails validation or cannot be executed now."""


class DriverError(PiezoHilError, RuntimeError):
    """An I/O driver failure (open, read, write, health)."""


class RecordingError(PiezoHilError, OSError):
    """A run file that cannot be written or read."""


def _fields_at(model, loc: tuple) -> list[str]:
    """Field names of the (nested) pydantic model that holds ``loc[-1]``; empty if unknown."""
    from typing import get_args

    from pydantic import BaseModel

    for part in loc[:-1]:
        if isinstance(part, int):  # an item of a list field: same model
            continue
        field = model.model_fields.get(str(part)) if model is not None else None
        ann = field.annotation if field is not None else None
        candidates = (ann, *get_args(ann)) if ann is not None else ()
        model = next((c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)), None)
    return sorted(model.model_fields) if model is not None else []


def validation_message(err, source: str = "", *, root: str = "", model=None, quiet: bool = False,
                       raw_messages: bool = False, whole_inputs: bool = False, shown=repr, clause=None,
                       max_errors: int | None = None, tags=()) -> str:
    """The one formatter of pydantic errors at the edges: one clause per error, joined by ``"; "``.

    A clause is ``where: message (got value)`` with ``where`` the field path after ``source``
    (``source.field.path``; ``source`` alone for a model-level error, ``root`` if both are empty,
    no ``where:`` at all if that is empty too). Identical clauses are given once.

    Parameters
    ----------
    err : pydantic.ValidationError
        The error.
    source : str
        Prefix of every field path (a file name, ``"remote"``, ``"sim.inject('x')"``).
    root : str
        ``where`` of a model-level error when ``source`` is empty (e.g. ``"(root)"``).
    model : type of pydantic.BaseModel, optional
        The validated model: an unknown field's message then lists the valid ones.
    quiet : bool
        Quote no value (``(got ...)`` is left out).
    raw_messages : bool
        Keep pydantic's ``"Value error, "`` in front of a validator's own message.
    whole_inputs : bool
        Quote a dict input too (by default a model-level check names its own values, and a whole
        section dumped after it is noise).
    shown : callable
        How a value is quoted (default :func:`repr`).
    clause : callable, optional
        ``clause(error) -> str | None``: the caller's own clause for an error, None for the default.
    max_errors : int, optional
        Clauses given at most; the rest are counted (``and N more errors``).
    tags : collection of str
        Tags of a discriminated union: a location starting with one drops it (no field the user wrote).

    Examples
    --------
    >>> from pydantic import BaseModel, ConfigDict, Field, ValidationError
    >>> class Amp(BaseModel):
    ...     model_config = ConfigDict(extra="forbid")
    ...     gain: float = Field(1.0, gt=0)
    >>> try:
    ...     Amp.model_validate({"gain": -1, "gian": 2})
    ... except ValidationError as exc:
    ...     print(validation_message(exc, "amp", model=Amp))
    amp.gain: Input should be greater than 0 (got -1); amp.gian: unknown field; valid fields are gain (got 2)
    """
    parts = []
    for e in err.errors(include_url=False):
        if e["loc"] and e["loc"][0] in tags:
            e = {**e, "loc": e["loc"][1:]}
        text = clause(e) if clause is not None else None
        if text is None:
            loc = ".".join(str(p) for p in e["loc"])
            where = f"{source}.{loc}" if source and loc else (source or loc or root)
            msg = e["msg"] if raw_messages else e["msg"].removeprefix("Value error, ")
            if model is not None and e["type"] == "extra_forbidden":
                valid = _fields_at(model, e["loc"])
                msg = "unknown field" + (f"; valid fields are {', '.join(valid)}" if valid else "")
            got = e.get("input")
            text = f"{where}: {msg}" if where else msg
            if not quiet and (whole_inputs or not isinstance(got, dict)):
                text += f" (got {shown(got)})"
        parts.append(text)
    parts = list(dict.fromkeys(parts))
    if max_errors is not None and len(parts) > max_errors:  # e.g. every point of a long trajectory
        parts = parts[:max_errors] + [f"and {len(parts) - max_errors} more errors"]
    return "; ".join(parts)
