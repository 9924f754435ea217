"""Learned inputs (``piezo-hil learn``) as files next to the model they were learned with.

A learned input belongs to one model file, one loop rate, one shaper and one compensation
chain: the feed-forward was learned through them. It is stored at
``<model dir>/<model stem>.learned/<name>.npz`` (:func:`learned_path`), a numpy archive read
with ``allow_pickle=False``:

- ``input_um``: float64, shape (n,), the shaper's input at the loop rate (what the daemon plays
  as a trajectory, preview off);
- ``target_um``: float64, shape (n,), the path it was learned to follow (lead-in and settling
  holds included);
- ``meta``: a 0-d string array holding one JSON object, :class:`LearnedMeta` (``version``,
  ``name``, ``model_sha256`` of the model file's bytes, ``sample_rate_hz``, ``shaper`` and
  ``chain`` as the daemon's status reports them, the per-iteration errors, ``created``).

:func:`replay_input` is what the daemon's ``replay`` command reads: it refuses a file learned
with another model file (its sha256), rate, shaper or chain, or whose input leaves the model's
identified output range. Errors name the field, the value and the bound: :class:`ConfigError`
for a file that is not a valid learned input, :class:`CommandError` for one that does not
belong to the daemon as it is.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

from piezo_hil.edges import strictjson
from piezo_hil.edges.modelfile import CompensationModel, model_from_dict, model_to_dict
from piezo_hil.errors import CommandError, ConfigError, validation_message

__all__ = ["FORMAT", "VERSION", "LearnedName", "LearnedMeta", "LearnedIteration", "LearnedInput", "check_name",
           "learned_dir", "learned_path", "load_learned", "save_learned", "model_sha256", "replay_input"]

FORMAT = "piezo-hil/learned-input"
VERSION = 1
_ARRAYS = ("input_um", "target_um", "meta")
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]{0,63}")
_META_MAX_BYTES = 1 << 16


def check_name(name: str) -> str:
    """``name`` if it is a plain file name for a learned input, else :class:`CommandError` saying why.

    1 to 64 letters, digits, ``_ . + -``, not starting with ``.``, without ``..``: no path
    separator can reach another folder.
    """
    if not isinstance(name, str) or not _NAME.fullmatch(name) or ".." in name:
        raise CommandError(f"name = {str(name)[:80]!r} must be a plain file name: 1 to 64 letters, digits, "
                           "'_', '.', '+', '-', not starting with '.', without '..' or a path separator")
    return name


LearnedName = Annotated[str, AfterValidator(check_name)]
"""A learned input's name, validated by :func:`check_name` (a pydantic field type)."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True, frozen=True)


class LearnedIteration(_Strict):
    """One trial: its error against the target, in % of the target's range."""

    iteration: int = Field(ge=0)
    rms_error_percent: float = Field(ge=0)
    max_error_percent: float = Field(ge=0)
    run: str | None = None


class LearnedMeta(_Strict):
    """The ``meta`` JSON of a learned-input file."""

    format: Literal["piezo-hil/learned-input"]
    version: Literal[1]
    name: LearnedName
    model_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    model_file: str
    sample_rate_hz: float = Field(gt=0)
    shaper: dict[str, Any]
    chain: dict[str, Any]
    hysteresis_compensation: bool
    gain: float = Field(gt=0, le=1)
    path: dict[str, Any]
    lead_samples: int = Field(ge=0)
    iterations: list[LearnedIteration] = Field(min_length=1)
    best_iteration: int = Field(ge=0)
    created: str


@dataclass(frozen=True, eq=False)
class LearnedInput:
    """A learned input read back: the arrays and their validated ``meta``."""

    input_um: np.ndarray
    target_um: np.ndarray
    meta: LearnedMeta


def learned_dir(model_path: str | Path) -> Path:
    """``<model dir>/<model stem>.learned``: where the inputs learned with ``model_path`` are kept."""
    p = Path(model_path)
    return p.parent / f"{p.stem}.learned"


def learned_path(model_path: str | Path, name: str) -> Path:
    """The file of learned input ``name`` of ``model_path`` (``name`` checked by :func:`check_name`)."""
    return learned_dir(model_path) / f"{check_name(name)}.npz"


def model_sha256(raw: bytes) -> str:
    """The sha256 (hex) of a model file's bytes: what a learned input is bound to."""
    return hashlib.sha256(raw).hexdigest()


def save_learned(path: str | Path, input_um, target_um, meta: dict[str, Any]) -> Path:
    """Validate and write a learned input atomically (a temporary file in the same folder, then rename).

    Raises
    ------
    ConfigError
        For arrays or ``meta`` that :func:`load_learned` would refuse.
    """
    path = Path(path)
    arrays = {"input_um": np.ascontiguousarray(input_um, dtype=np.float64),
              "target_um": np.ascontiguousarray(target_um, dtype=np.float64)}
    _check_arrays(arrays, None, str(path))
    text = json.dumps(_meta(meta, str(path)).model_dump(mode="json"), allow_nan=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays, meta=np.array(text))
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_learned(path: str | Path, max_samples: int, *, bound: str = "commands.max_trajectory_samples",
                 shown: str | None = None) -> LearnedInput:
    """Read and validate a learned-input file.

    Parameters
    ----------
    path : str or Path
        The ``.npz`` file.
    max_samples : int
        Longest input (samples); the name of the bound in messages is ``bound``.
    shown : str, optional
        The file's name in messages (default ``path``).

    Raises
    ------
    ConfigError
        For a file that cannot be read, is not a numpy archive of exactly ``input_um``,
        ``target_um`` and ``meta``, holds pickled objects, non-float64 or non-finite samples
        (naming the first), arrays of different lengths or longer than ``max_samples``, or a
        ``meta`` that fails :class:`LearnedMeta` (naming the field, the value and the bound).
    """
    shown = str(path) if shown is None else shown
    cap = 16 * int(max_samples) + 2 * _META_MAX_BYTES  # two float64 arrays and the meta, uncompressed
    try:
        size = os.stat(path).st_size
        if size > cap:
            raise ConfigError(f"learned input {shown}: {size} bytes, more than two arrays of {bound} = "
                              f"{max_samples} samples take")
        npz = np.load(path, allow_pickle=False)
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise ConfigError(f"learned input {shown}: a single array, not an archive of {list(_ARRAYS)}")
        with npz:
            if sorted(npz.files) != sorted(_ARRAYS):
                raise ConfigError(f"learned input {shown}: arrays {sorted(npz.files)[:8]}, expected exactly "
                                  f"{list(_ARRAYS)}")
            for name in _ARRAYS:  # the uncompressed size, before anything is inflated
                if npz.zip.getinfo(f"{name}.npy").file_size > cap:
                    raise ConfigError(f"learned input {shown}: {name} inflates beyond {cap} bytes")
            arrays = {name: npz[name] for name in _ARRAYS}
    except FileNotFoundError:
        raise ConfigError(f"learned input {shown}: no such file") from None
    except OSError as err:
        raise ConfigError(f"learned input {shown}: cannot read ({err.strerror or err})") from None
    except (ValueError, zipfile.BadZipFile, EOFError) as err:  # ValueError: a pickle, a bad header
        raise ConfigError(f"learned input {shown}: not a learned-input archive ({err})") from None
    meta = arrays.pop("meta")
    if meta.dtype.kind != "U" or meta.ndim != 0 or meta.size * meta.itemsize > _META_MAX_BYTES:
        raise ConfigError(f"learned input {shown}: meta must be one JSON string of at most {_META_MAX_BYTES} bytes, "
                          f"got dtype {meta.dtype}, shape {meta.shape}")
    _check_arrays(arrays, (max_samples, bound), shown)
    try:
        data = strictjson.loads(str(meta))
    except (ValueError, RecursionError) as err:
        raise ConfigError(f"learned input {shown}: meta is not JSON ({err})") from None
    return LearnedInput(arrays["input_um"], arrays["target_um"], _meta(data, shown))


def _meta(data: Any, shown: str) -> LearnedMeta:
    try:
        return LearnedMeta.model_validate(data)
    except ValidationError as err:
        raise ConfigError(validation_message(err, f"learned input {shown}: meta", root="meta", model=LearnedMeta,
                                             max_errors=5)) from None


def _check_arrays(arrays: dict[str, np.ndarray], bound: tuple[int, str] | None, shown: str) -> None:
    for name, x in arrays.items():
        if x.dtype != np.float64 or x.ndim != 1:
            raise ConfigError(f"learned input {shown}: {name} must be float64 of shape (n,), got {x.dtype}, "
                              f"shape {x.shape}")
        if bound is not None and not 2 <= x.shape[0] <= bound[0]:
            raise ConfigError(f"learned input {shown}: {name} has {x.shape[0]} samples, outside [2, {bound[0]}] "
                              f"({bound[1]})")
        bad = np.flatnonzero(~np.isfinite(x))
        if bad.size:
            raise ConfigError(f"learned input {shown}: {name}[{int(bad[0])}] = {float(x[bad[0]])} must be finite")
    a, b = arrays["input_um"], arrays["target_um"]
    if a.shape != b.shape:
        raise ConfigError(f"learned input {shown}: input_um has {a.shape[0]} samples, target_um {b.shape[0]}: "
                          "they must be equal")


def replay_input(model_path: str | None, name: str, model: CompensationModel, *, max_samples: int,
                 max_model_bytes: int, sample_rate_hz: float, shaper: dict[str, Any], chain: dict[str, Any],
                 hysteresis_compensation: bool, range_um: tuple[float, float]) -> LearnedInput:
    """The learned input ``name`` of the loaded model, if it may be played as the daemon is now.

    Parameters
    ----------
    model_path : str or None
        The loaded model's file (None: loaded without one, nothing is learned for it).
    name : str
        The learned input (:func:`check_name`).
    model : CompensationModel
        The loaded model: its file must still hold it (else the sha256 would not be the loaded one's).
    max_samples, max_model_bytes : int
        ``commands.max_trajectory_samples``, ``commands.max_model_bytes``.
    sample_rate_hz, shaper, chain, hysteresis_compensation
        The loop's rate, the shaper and chain as the status reports them, and hysteresis compensation.
    range_um : (float, float)
        The model's identified output range: the input must stay inside.

    Raises
    ------
    ConfigError
        The file is missing or not a valid learned input (:func:`load_learned`).
    CommandError
        It was learned with another model file, rate, shaper or chain, or leaves ``range_um``.
    """
    if model_path is None:
        raise CommandError("the loaded model has no file, so nothing learned belongs to it")
    path = learned_path(model_path, name)
    if not path.is_file():
        raise ConfigError(f"no learned input {name!r} for model {Path(model_path).name} (looked for {path}); "
                          "learn it first (piezo-hil learn)")
    sha = _loaded_sha256(Path(model_path), model, max_model_bytes)
    learned = load_learned(path, max_samples, shown=name)
    m = learned.meta
    if m.model_sha256 != sha:
        raise CommandError(f"{name!r} was learned with model {m.model_sha256[:8]}, loaded {sha[:8]}: learn again")
    if not math.isclose(m.sample_rate_hz, float(sample_rate_hz), rel_tol=1e-12):
        raise CommandError(f"{name!r} was learned at sample_rate_hz = {m.sample_rate_hz:g} Hz, the loop runs at "
                           f"{float(sample_rate_hz):g} Hz: learn again")
    if m.shaper != _json(shaper):
        raise CommandError(f"{name!r} was learned with shaper {_shaper_text(m.shaper)}, the daemon has "
                           f"{_shaper_text(shaper)}: select that shaper again, or learn again")
    if (m.chain, m.hysteresis_compensation) != (_json(chain), bool(hysteresis_compensation)):
        raise CommandError(f"{name!r} was learned on chain {_chain_text(m.chain, m.hysteresis_compensation)}, the "
                           f"daemon has {_chain_text(chain, hysteresis_compensation)}: switch back "
                           "(hysteresis_compensation), or learn again")
    lo, hi = (float(v) for v in range_um)
    out = np.flatnonzero((learned.input_um < lo) | (learned.input_um > hi))
    if out.size:
        i = int(out[0])
        raise CommandError(f"{name!r}: input_um[{i}] = {learned.input_um[i]:.6g} um is outside the model's "
                           f"identified output range [{lo:g}, {hi:g}] um")
    return learned


def _loaded_sha256(path: Path, model: CompensationModel, max_bytes: int) -> str:
    """The sha256 of ``path``'s bytes, once they are seen to hold ``model`` (the file may have changed since)."""
    try:
        with open(path, "rb") as f:
            raw = f.read(max_bytes + 1)
    except OSError as err:
        raise CommandError(f"cannot read the loaded model's file {path} ({err.strerror or err})") from None
    try:
        same = len(raw) <= max_bytes and model_to_dict(model_from_dict(strictjson.loads(raw))) == model_to_dict(model)
    except (ValueError, RecursionError):  # ConfigError is a ValueError
        same = False
    if not same:
        raise CommandError(f"the model file {path.name} no longer holds the loaded model (changed since it was "
                           "loaded): reload_model it, then learn again")
    return model_sha256(raw)


def _json(value: Any) -> Any:
    """``value`` as JSON gives it back (tuples as lists), for comparing with a stored ``meta``."""
    return json.loads(json.dumps(value))


def _shaper_text(s: dict[str, Any]) -> str:
    return (f"{s.get('name')!r} (omega_n_rad_s = {s.get('omega_n_rad_s')}, zeta = {s.get('zeta')}, "
            f"{s.get('impulses')} impulses over {s.get('delay_samples')} samples)")


def _chain_text(c: dict[str, Any], hyst: bool) -> str:
    return f"{c.get('name')!r} (hysteresis compensation {'on' if hyst else 'off'}, stages {c.get('stages')})"
