"""The daemon's configuration: one pydantic model, read from TOML, checked before the loop runs.

Every section rejects unknown keys, non-finite numbers and values of the wrong type
(strict: ``"no"`` is not a bool nor ``"45"`` a number; an integer is a valid float), and
every error names the field, the value and the bound or the expected type. Cross-field
checks that keep the actuator safe live here too (0 V inside the voltage range, a fault
ramp the slew limit can follow, a buffer at least one block deep), so a config that
loads is one the loop can run.

Paths: ``model`` and ``commands.model_dir`` are resolved relative to the config file's
folder; ``runs_dir`` is relative to the working directory (like ``--runs``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from piezo_hil.errors import ConfigError, validation_message
from piezo_hil.paths import config_path, read_toml
from piezo_hil.edges.rig import RIG_PATTERN

__all__ = [
    "DaemonConfig",
    "RunsConfig",
    "DriverConfig",
    "LimitsConfig",
    "SafetyConfig",
    "SensorConfig",
    "OverrunConfig",
    "PacingConfig",
    "WatchdogConfig",
    "CompensationConfig",
    "CommandsConfig",
    "StatusConfig",
    "ZenohConfig",
    "SecurityConfig",
    "DEFAULT_CONFIG",
    "load_config",
    "config_from_dict",
    "format_validation_error",
    "redact_secrets",
    "REDACTED",
]

DEFAULT_CONFIG = config_path("daemon_sim.toml")
"""The shipped default: the simulated cantilever."""

REDACTED = "<redacted>"
"""What a secret's value becomes in run files (see :func:`redact_secrets`)."""

_SECRET_WORDS = ("auth", "usrpwd", "password", "secret", "key")


def redact_secrets(config: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of a config dict without secrets, for run files and anything else written.

    In ``zenoh.options`` and ``driver.options`` (free-form settings that may log in to a
    router or a plant) every value whose key path contains ``auth``, ``usrpwd``,
    ``password``, ``secret`` or ``key`` becomes :data:`REDACTED`. The ``[security]`` section
    holds only file names and user names, never a password.

    Examples
    --------
    >>> redact_secrets({"zenoh": {"options": {"transport/auth/usrpwd": {"user": "u", "password": "p"}}}})
    {'zenoh': {'options': {'transport/auth/usrpwd': '<redacted>'}}}
    """
    out = dict(config)
    for section in ("zenoh", "driver"):
        part = out.get(section)
        if isinstance(part, Mapping) and isinstance(part.get("options"), Mapping):
            out[section] = {**part, "options": _redact(part["options"], section + "/options")}
    return out


def _redact(value: Any, path: str) -> Any:
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            sub = f"{path}/{k}"
            out[k] = REDACTED if any(w in sub.lower() for w in _SECRET_WORDS) else _redact(v, sub)
        return out
    if isinstance(value, (list, tuple)):
        return [_redact(v, path) for v in value]
    return value


class _Section(BaseModel):
    # strict: a TOML string is never taken for a bool or a number (an int is a valid float)
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, validate_default=True, strict=True)


class DriverConfig(_Section):
    """Which driver moves the samples (entry-point name) and its own options."""

    name: str = Field("sim", min_length=1)
    options: dict[str, Any] = Field(default_factory=dict)


class LimitsConfig(_Section):
    """The amplifier's safe output: every voltage sample is clamped to these, whatever the commands.

    Attributes
    ----------
    v_min, v_max : float
        Output voltage range (V); must contain 0 V (disarmed means 0 V).
    slew_v_per_s : float
        Largest voltage change per second (V/s); per sample ``slew_v_per_s / sample_rate_hz``.
    """

    v_min: float = -40.0
    v_max: float = 40.0
    slew_v_per_s: float = Field(400_000.0, gt=0)

    @model_validator(mode="after")
    def _range(self) -> LimitsConfig:
        if not self.v_min < self.v_max:
            raise ValueError(f"v_min = {self.v_min} V must be below v_max = {self.v_max} V")
        if not self.v_min <= 0.0 <= self.v_max:
            raise ValueError(
                f"the range [{self.v_min}, {self.v_max}] V must contain 0 V (the disarmed output)"
            )
        return self


class SafetyConfig(_Section):
    """Fault behaviour: on a fault or a disarm the output ramps linearly to 0 V in ``ramp_ms``."""

    ramp_ms: float = Field(20.0, gt=0, le=10_000)


class SensorConfig(_Section):
    """Validity of the deflection sensor.

    Attributes
    ----------
    range_um : (float, float)
        Plausible deflection (um); samples outside it, or nan, are invalid.
    max_invalid_samples : int
        Consecutive invalid samples tolerated while armed; one more faults the loop.
    stuck_samples : int
        Consecutive bit-identical samples that mean a stuck sensor while armed (0: off;
        only meaningful with a noisy sensor).
    limit_um : float or None
        The deflection envelope: one valid sample with a larger magnitude while armed faults
        the loop at once (``kind: "deflection_limit"``) and ramps to 0 V. Default (None): twice
        the largest magnitude of the model's identified output range (30 um for the shipped
        model), so no accepted command reaches it while the model holds, and a path that
        excites the resonance (or a model that no longer fits) is stopped.
    """

    range_um: tuple[float, float] = (-200.0, 200.0)
    max_invalid_samples: int = Field(20, ge=0)
    stuck_samples: int = Field(0, ge=0)
    limit_um: float | None = Field(None, gt=0, le=1e4)

    @field_validator("range_um", mode="before")
    @classmethod
    def _pair(cls, v: Any) -> Any:
        return tuple(v) if isinstance(v, list) else v  # TOML and JSON have lists, no tuples

    @field_validator("range_um")
    @classmethod
    def _lo_hi(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not v[0] < v[1]:
            raise ValueError(f"must be (low, high) with low < high, got {list(v)}")
        return v


class OverrunConfig(_Section):
    """What a stall of the loop costs (software clock, or a driver clock the loop fell behind).

    Within ``buffer_ms`` of lateness the loop catches up by running blocks back to back and
    loses nothing (a DAQ's buffer). Beyond it the samples are counted as lost, the clock is
    resynchronised, and ``action`` decides: ``"fault"`` (ramp to 0 V, wait for re-arm) or
    ``"resync"`` (carry on).
    """

    buffer_ms: float = Field(20.0, gt=0, le=10_000)
    action: Literal["fault", "resync"] = "fault"


class PacingConfig(_Section):
    """Software clock for drivers without one.

    Attributes
    ----------
    enabled : bool
        False runs as fast as possible (``--no-pace``).
    spin_us : float
        The clock sleeps until this long before a block's release time, then spins (us);
        0 sleeps only.
    switch_interval_us : float
        Python's thread switch interval while the loop runs (``sys.setswitchinterval``; the
        interpreter's default is 5000 us): how long the loop may wait for the GIL held by
        another thread (recording, replies) after it wakes up.
    realtime_priority : int
        ``piezo-hil serve`` runs under ``SCHED_FIFO`` at this priority (1 to 99), its Zenoh
        and recording threads included; 0 (default) schedules it normally. Not granted
        (no root or CAP_SYS_NICE): a warning, and normal scheduling. Ignored when
        ``enabled`` is false (a flat-out loop would hold a CPU at real-time priority).
    """

    enabled: bool = True
    spin_us: float = Field(50.0, ge=0, le=10_000)
    switch_interval_us: float = Field(500.0, ge=50, le=100_000)
    realtime_priority: int = Field(0, ge=0, le=99)


class WatchdogConfig(_Section):
    """Driver supervision.

    Attributes
    ----------
    io_timeout_ms : float
        A block whose driver write + read takes longer than this faults the loop.
    health_interval_ms : float
        How often ``driver.health()`` is polled (ms of wall time).
    """

    io_timeout_ms: float = Field(100.0, gt=0)
    health_interval_ms: float = Field(200.0, gt=0)


class CompensationConfig(_Section):
    """The chain at start-up; commands change it at run time.

    ``omega_n_rad_s`` / ``zeta`` override the model's dynamics for the shaper design.
    ``transfer_ms``: switching the compensation (or the shaper) while armed is bumpless: the
    new compensator starts from the voltage on the actuator and the difference to the shaped
    reference fades out over this time as a raised cosine (:mod:`piezo_hil.chain`); 20 ms is
    ten periods of the shipped model's resonance, leaving under 1 % of the difference as
    vibration.
    ``omega_n_rad_s`` / ``zeta`` override the model's dynamics for the shaper design (within
    the bounds of a shaper command: :meth:`piezo_hil.commands.CommandLimits.for_model`).
    ``max_shaper_delay_ms`` bounds every shaper's duration, and sizes its input history;
    default 8 periods of the model's resonance (16 ms at 492 Hz).
    ``chain``: ``"full"`` (default) compensates with every stage the model has (lag model, creep
    inverse, asymmetric or classical PI inverse, lag inverse); ``"paper"`` with the paper's chain
    (shaper -> classical PI inverse -> limiter). The ``hysteresis_compensation`` command switches it.
    """

    shaper: str = Field("zvd", min_length=1)
    chain: Literal["paper", "full"] = "full"
    omega_n_rad_s: float | None = Field(None, gt=0)
    zeta: float | None = Field(None, ge=0, lt=1)
    hysteresis_compensation: bool = True
    transfer_ms: float = Field(20.0, gt=0, le=10_000)
    max_shaper_delay_ms: float | None = Field(None, gt=0, le=1000)


class CommandsConfig(_Section):
    """Limits of the ``cmd`` queryable.

    Attributes
    ----------
    queue_size : int
        Commands waiting for a block boundary; more are shed with a counted reason.
    max_per_block : int
        Commands applied at one block boundary (a flood cannot stall the loop).
    max_payload_bytes : int
        Larger payloads are refused before parsing.
    max_trajectory_samples : int
        Longest trajectory after resampling to the loop rate (samples).
    reply_timeout_s : float
        How long a query waits for the loop before replying with an error.
    max_rate_hz : float
        Commands accepted per second from one client session (token bucket, bursts up to
        ``queue_size``; all sessions together: 4 times that); the excess is shed before
        parsing, so a flood costs the loop (which shares the interpreter) little. A disarm
        is never shed.
    model_dir : Path or None
        The only folder ``reload_model`` reads from (symlinks resolved; a relative command path
        is taken from here); relative to the config file. Default: the folder of ``model``.
        The configured ``model`` itself may always be reloaded.
    max_model_bytes : int
        Larger model files are refused. Reading and validating one holds the interpreter lock
        the loop shares: 64 KiB take 2-4 ms (a model is about 2 KB), 1 MiB 27-50 ms.
    """

    queue_size: int = Field(64, ge=1, le=100_000)
    max_per_block: int = Field(8, ge=1, le=1000)
    max_payload_bytes: int = Field(1 << 20, ge=64)
    max_trajectory_samples: int = Field(1_200_000, ge=2)
    reply_timeout_s: float = Field(2.0, gt=0, le=600)
    max_rate_hz: float = Field(500.0, gt=0)
    model_dir: Path | None = Field(None, strict=False)
    max_model_bytes: int = Field(1 << 16, ge=1024, le=1 << 24)


class StatusConfig(_Section):
    """Publication rates: ``status`` at ``rate_hz``, loop statistics into the run every ``stats_interval_s``."""

    rate_hz: float = Field(5.0, gt=0, le=100)
    stats_interval_s: float = Field(1.0, gt=0)


class ZenohConfig(_Section):
    """Session: peer on explicit endpoints (multicast scouting is always off).

    ``options`` are extra ``path -> value`` settings (e.g. authentication), passed to
    :func:`piezo_hil.zenoh_session.open_session`.
    """

    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    options: dict[str, Any] = Field(default_factory=dict)


class SecurityConfig(_Section):
    """Who may talk to the daemon over Zenoh (off by default); see :mod:`piezo_hil.security`.

    Attributes
    ----------
    enabled : bool
        Require Zenoh user/password authentication of every session connecting to the
        daemon, and apply access control: commands from ``operators`` only.
    dictionary_file : Path
        Zenoh usrpwd dictionary: the accepted ``user:password`` lines (relative to the
        config file's folder).
    operators : list of str
        Users allowed to send commands (query ``cmd``).
    observers_read : bool
        Every authenticated user may read telemetry, status and the liveliness token
        (True), or only the operators.
    user, password_file : str, Path, optional
        The daemon's own credentials, presented when it connects to a router or peer
        that requires authentication, with or without ``enabled`` (``password_file``:
        first line, relative to the config file's folder; like ``dictionary_file`` it
        must not be readable by other users). This is the place for router credentials:
        they never reach a run file, unlike ``zenoh.options``, whose secrets are redacted.
        ``user`` must be the config's ``rig``: the lab router lets user ``D`` serve
        ``piezo/D/...`` only (:func:`piezo_hil.service.security.lab_access_control`).
    archivers : list of str
        Users (besides the operators) allowed to confirm that a run is archived (query
        ``runs/<name>/archived``), which lets retention delete the rig's copy; see
        ``docs/archive.md``.
    """

    enabled: bool = False
    dictionary_file: Path | None = Field(None, strict=False)
    operators: list[str] = Field(default_factory=list)
    observers_read: bool = True
    user: str | None = Field(None, min_length=1)
    password_file: Path | None = Field(None, strict=False)
    archivers: list[str] = Field(default_factory=list)

    @model_validator(mode="after")
    def _complete(self) -> SecurityConfig:
        bad = [u for u in self.operators + self.archivers if not u or ":" in u]
        if bad:
            raise ValueError(f"operators: {bad} are not user names (non-empty, no ':')")
        if (self.user is None) != (self.password_file is None):
            raise ValueError("user and password_file go together (the daemon's own credentials)")
        if self.enabled and (self.dictionary_file is None or not self.operators):
            raise ValueError("enabled = true needs dictionary_file (the accepted user:password lines) "
                             "and at least one of them in operators")
        return self


class RunsConfig(_Section):
    """``[runs]``: retention of the run folder and the ``runs`` queryable (``docs/archive.md``).

    Attributes
    ----------
    retention_gb : float, optional
        Keep at most this many GB (1e9 bytes) of run files: beyond, the oldest runs the
        archive has confirmed are deleted. Never an unconfirmed run or one being written.
    keep_free_gb : float, optional
        Keep at least this much free space on the run folder's disk, the same way.
    prune_interval_s : float
        How often retention is checked (also after every archive confirmation).
    max_chunk_bytes : int
        Largest chunk one fetch query of a run file may ask for.
    max_concurrent_reads : int
        Fetch and confirmation queries served at once; more are refused with "busy".
    """

    retention_gb: float | None = Field(None, gt=0, le=1e6)
    keep_free_gb: float | None = Field(None, ge=0, le=1e6)
    prune_interval_s: float = Field(60.0, ge=0.1, le=86_400)
    max_chunk_bytes: int = Field(1 << 20, ge=4096, le=16 << 20)
    max_concurrent_reads: int = Field(4, ge=1, le=64)


class DaemonConfig(_Section):
    """Everything ``piezo-hil serve`` needs, validated at load.

    Attributes
    ----------
    rig : str
        Zenoh key prefix ``piezo/<rig>``; 1 to 64 letters, digits, ``_ . -``, starting
        with a letter or digit (no wildcard).
    sample_rate_hz : float
        Loop sample rate, 1 to 100 kHz.
    block_size : int
        Samples per block (default 20: 1 ms at 20 kHz).
    model : Path or None
        Compensation model file (:mod:`piezo_hil.modelfile`), relative to the config file.
    runs_dir : Path
        Folder for run files (MCAP).
    """

    rig: str = Field("sim", pattern=RIG_PATTERN)
    sample_rate_hz: float = Field(20_000.0, ge=1_000.0, le=100_000.0)
    block_size: int = Field(20, ge=1, le=65_536)
    model: Path | None = Field(None, strict=False)
    runs_dir: Path = Field(Path("runs"), strict=False)
    driver: DriverConfig = DriverConfig()
    limits: LimitsConfig = LimitsConfig()
    safety: SafetyConfig = SafetyConfig()
    sensor: SensorConfig = SensorConfig()
    overrun: OverrunConfig = OverrunConfig()
    pacing: PacingConfig = PacingConfig()
    watchdog: WatchdogConfig = WatchdogConfig()
    compensation: CompensationConfig = CompensationConfig()
    commands: CommandsConfig = CommandsConfig()
    status: StatusConfig = StatusConfig()
    zenoh: ZenohConfig = ZenohConfig()
    security: SecurityConfig = SecurityConfig()
    runs: RunsConfig = RunsConfig()

    @model_validator(mode="after")
    def _consistent(self) -> DaemonConfig:
        block_ms = 1000.0 * self.block_size / self.sample_rate_hz
        if block_ms > 100.0:
            raise ValueError(
                f"block_size: {self.block_size} samples at {self.sample_rate_hz} Hz is {block_ms:.3g} ms; "
                "a block must be at most 100 ms"
            )
        if self.overrun.buffer_ms < block_ms:
            raise ValueError(
                f"overrun.buffer_ms: {self.overrun.buffer_ms} ms is shorter than one block "
                f"({block_ms:.3g} ms = block_size {self.block_size} / sample_rate_hz {self.sample_rate_hz}); "
                "must be at least one block"
            )
        worst_v = max(abs(self.limits.v_min), abs(self.limits.v_max))
        reach_v = self.limits.slew_v_per_s * self.safety.ramp_ms / 1000.0
        if reach_v < worst_v:
            raise ValueError(
                f"safety.ramp_ms: {self.safety.ramp_ms} ms at limits.slew_v_per_s {self.limits.slew_v_per_s} V/s "
                f"moves only {reach_v:.3g} V, less than the {worst_v} V the output may have to ramp down; "
                f"ramp_ms must be >= {1000.0 * worst_v / self.limits.slew_v_per_s:.3g} ms"
            )
        ramp_samples = self.safety.ramp_ms * self.sample_rate_hz / 1000.0
        if ramp_samples < 1.0:
            raise ValueError(
                f"safety.ramp_ms: {self.safety.ramp_ms} ms is shorter than one sample at {self.sample_rate_hz} Hz"
            )
        user = self.security.user
        if user is not None and user != self.rig:
            raise ValueError(
                f"security.user: {user!r} is not the rig {self.rig!r}; the lab router lets a daemon user serve "
                f"the rig of its own name only (user {user!r} serves piezo/{user}/... only), so this daemon would "
                f"connect and publish nothing: log in as user = {self.rig!r} or set rig = {user!r}"
            )
        return self

    @property
    def block_period_s(self) -> float:
        """Duration of one block (s)."""
        return self.block_size / self.sample_rate_hz

    @property
    def ramp_samples(self) -> int:
        """Samples of the ramp to 0 V (at least 1)."""
        return max(1, int(round(self.safety.ramp_ms * self.sample_rate_hz / 1000.0)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of the full config, secrets redacted (recorded in every run)."""
        return redact_secrets(self.model_dump(mode="json"))


def format_validation_error(err: ValidationError, source: str) -> str:
    """One clause per failing field: ``source: field.path: message (got value)``."""
    return f"{source}: " + validation_message(err, root="(root)")


def _set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    node = data
    *parents, leaf = dotted.split(".")
    for name in parents:
        child = node.get(name)
        if not isinstance(child, dict):
            child = {}
            node[name] = child
        node = child
    node[leaf] = value


def config_from_dict(
    data: dict[str, Any],
    *,
    base_dir: Path | None = None,
    overrides: dict[str, Any] | None = None,
    source: str = "config",
) -> DaemonConfig:
    """Validate a config dict (e.g. parsed TOML).

    Parameters
    ----------
    data : dict
        Sections and keys as in ``configs/daemon_sim.toml``. Not modified.
    base_dir : Path, optional
        Folder a relative ``model`` path is resolved against.
    overrides : dict, optional
        ``"dotted.key" -> value`` applied before validation (``None`` values are skipped),
        e.g. ``{"rig": "bench", "pacing.enabled": False, "zenoh.listen": ["tcp/127.0.0.1:7447"]}``.
    source : str
        Named in error messages.

    Raises
    ------
    ConfigError
        Naming every failing field, its value and the bound.
    """
    merged: dict[str, Any] = _deep_copy(data)
    for dotted, value in (overrides or {}).items():
        if value is not None:
            _set_dotted(merged, dotted, value)
    model = merged.get("model")
    if isinstance(model, str) and model and base_dir is not None and not Path(model).is_absolute():
        merged["model"] = str((base_dir / model).resolve())
    commands = merged.get("commands")
    if isinstance(commands, dict) and base_dir is not None:
        value = commands.get("model_dir")
        if isinstance(value, str) and value and not Path(value).is_absolute():
            commands["model_dir"] = str((base_dir / value).resolve())
    security = merged.get("security")
    if isinstance(security, dict) and base_dir is not None:
        for name in ("dictionary_file", "password_file"):
            value = security.get(name)
            if isinstance(value, str) and value and not Path(value).is_absolute():
                security[name] = str((base_dir / value).resolve())
    try:
        return DaemonConfig.model_validate(merged)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source)) from None


def _deep_copy(data: Any) -> Any:
    if isinstance(data, dict):
        return {k: _deep_copy(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_deep_copy(v) for v in data]
    return data


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> DaemonConfig:
    """Read a TOML config file (default :data:`DEFAULT_CONFIG`) and validate it.

    Parameters
    ----------
    path : str or Path, optional
        The config file.
    overrides : dict, optional
        ``"dotted.key" -> value`` from the command line (see :func:`config_from_dict`).

    Raises
    ------
    ConfigError
        If the file cannot be read, is not TOML, or fails validation.

    Examples
    --------
    >>> cfg = load_config(overrides={"rig": "bench", "pacing.enabled": False})
    >>> cfg.rig, cfg.pacing.enabled
    ('bench', False)
    """
    path = Path(DEFAULT_CONFIG if path is None else path)
    data = read_toml(path, f"config file {path}")
    return config_from_dict(data, base_dir=path.resolve().parent, overrides=overrides, source=f"config file {path}")
