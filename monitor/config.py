"""The monitor's TOML configuration (docs/contract.md: Configuration), validated at start-up.

Every section is a pydantic model with ``extra="forbid"`` and strict types, so
an unknown key or a wrong type is caught before anything starts. A problem is
reported as :class:`ConfigError`, whose text is one line naming the file and
the key path (``zenoh.listen[0]``, ``actuators."s/a".max_temp_c``). Defaults
are the contract's: a router on ``tcp/127.0.0.1:7447``, prefix ``piezo``,
state in ``./piezowatch-state``, HTTP on ``127.0.0.1:8321``.

>>> cfg = load_config(None)
>>> cfg.zenoh.mode, cfg.zenoh.listen, cfg.zenoh.prefix, cfg.state.dir, cfg.http.listen
('router', ['tcp/127.0.0.1:7447'], 'piezo', './piezowatch-state', '127.0.0.1:8321')
>>> try:
...     load_config(None, listen=["tcp/localhost"])
... except ConfigError as err:
...     print(err)
<command line>: zenoh.listen[0]: 'tcp/localhost' is not an endpoint (proto/host:port)
"""

from __future__ import annotations

import json
import os
import re
import socket
import tomllib
from collections.abc import Sequence
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from piezowatch.ingest.keys import valid_name

# Link protocols zenoh 1.x speaks; "unixsock-stream" takes a path, the rest host:port.
HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_HOST_PORT = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})\Z")
_PREFIX = re.compile(r"[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*\Z")


class ConfigError(ValueError):
    """A configuration problem; ``str()`` is one line: ``FILE: KEY: what is wrong``."""

    def __init__(self, source: str, key: str, message: str):
        self.source, self.key, self.message = source, key, message
        super().__init__(f"{source}: {key}: {message}" if key else f"{source}: {message}")


def check_endpoint(ep: str) -> str:
    """A zenoh locator ``proto/host:port`` (optionally ``?metadata`` / ``#config``).

    >>> check_endpoint("tcp/[::1]:7447"), check_endpoint("unixsock-stream//tmp/z.sock")
    ('tcp/[::1]:7447', 'unixsock-stream//tmp/z.sock')
    """
    proto, sep, rest = ep.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if sep and proto == "unixsock-stream" and address:
        return ep
    if proto not in HOST_PORT_PROTOCOLS and sep:
        raise ValueError(f"{ep!r} has unknown protocol {proto!r} "
                         f"(one of {', '.join(HOST_PORT_PROTOCOLS + ('unixsock-stream',))})")
    m = _HOST_PORT.match(address) if sep else None
    if not m or not 0 < int(m.group(2)) < 65536:
        raise ValueError(f"{ep!r} is not an endpoint (proto/host:port)")
    return ep


def check_host_port(value: str) -> str:
    """``host:port`` for the HTTP API, or ``""`` to turn it off."""
    m = _HOST_PORT.match(value)
    if value and (not m or not 0 <= int(m.group(2)) < 65536):
        raise ValueError(f"{value!r} is not host:port (or \"\" to turn the API off)")
    return value


def check_prefix(value: str) -> str:
    if not _PREFIX.match(value):
        raise ValueError(f"{value!r} is not a key-expression prefix (chunks of [A-Za-z0-9_.-] joined by '/', no wildcards)")
    return value


def check_actuator_id(value: str) -> str:
    site, sep, actuator = value.partition("/")
    if not (sep and valid_name(site) and valid_name(actuator)):
        raise ValueError(f"{value!r} is not \"<site>/<actuator>\" with names of [A-Za-z0-9_.-]{{1,64}}")
    return value


def check_name(value: str) -> str:
    if not valid_name(value):
        raise ValueError(f"{value!r} is not a name of [A-Za-z0-9_.-]{{1,64}}")
    return value


def check_url(value: str) -> str:
    if not re.match(r"https?://[^/\s]+", value):
        raise ValueError(f"{value!r} is not an http:// or https:// URL")
    return value


Endpoint = Annotated[str, AfterValidator(check_endpoint)]
Url = Annotated[str, AfterValidator(check_url)]
ActuatorId = Annotated[str, AfterValidator(check_actuator_id)]
PositiveFloat = Annotated[float, Field(gt=0)]


class Section(BaseModel):
    # allow_inf_nan=False: TOML has nan and inf, and a NaN limit passes every comparison silently.
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class ZenohConfig(Section):
    mode: Literal["router", "peer", "client"] = "router"
    listen: list[Endpoint] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[Endpoint] = Field(default_factory=list)
    prefix: Annotated[str, AfterValidator(check_prefix)] = "piezo"
    queue_frames: Annotated[int, Field(ge=1)] = 4096    # receive queue; full = backpressure, not loss
    state_max_hz: PositiveFloat = 2.0                   # rate limit of each actuator's state topic
    config_file: str | None = None   # a zenoh JSON5 configuration passed through (TLS, mTLS, access control...)
    tls_cert: str | None = None      # PEM certificate of tls/ endpoints (listening, and presented when connecting)
    tls_key: str | None = None       # its private key (PEM)
    tls_ca: str | None = None        # PEM CA: drivers' certificates must be signed by it; verifies routers connected to
    tls_client_auth: bool = True     # with tls_ca and tls_cert: mutual TLS, a driver without a valid certificate is refused

    @model_validator(mode="after")
    def _client_connects(self):
        if self.mode == "client" and not self.connect and self.config_file is None:
            raise ValueError("connect: a client needs at least one endpoint to connect to (scouting is off)")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_key: give tls_cert and tls_key together")
        if self.config_file is None:  # else the file may carry the TLS settings itself
            if any(ep.startswith("tls/") for ep in self.listen) and self.tls_cert is None:
                raise ValueError("tls_cert: a tls/ listen endpoint needs tls_cert and tls_key")
            if any(ep.startswith("tls/") for ep in self.connect) and self.tls_ca is None:
                raise ValueError("tls_ca: a tls/ connect endpoint needs tls_ca, the CA that signed the router's certificate")
        return self

    def session_kwargs(self) -> dict[str, Any]:
        """Arguments of :func:`piezowatch.ingest.zenoh_io.open_session`."""
        from piezowatch.ingest.zenoh_io import TlsFiles

        tls = TlsFiles(self.tls_cert, self.tls_key, self.tls_ca, self.tls_client_auth)
        return {"mode": self.mode, "listen": list(self.listen), "connect": list(self.connect),
                "config_file": self.config_file, "tls": tls}


class StateConfig(Section):
    dir: str = "./piezowatch-state"
    checkpoint_s: PositiveFloat = 30.0   # wall-clock period of each actuator's checkpoint (also on stop)
    drain_s: PositiveFloat = 10.0        # SIGTERM: at most this long to hand over and flush the outbox


class ClusterConfig(Section):
    """``[cluster]``: monitor processes that share one fleet through zenoh (``run --workers N``)."""

    enabled: bool = False                # join the fleet's shards (implied by workers > 1)
    name: Annotated[str, AfterValidator(check_name)] = "piezowatch"  # processes with one name share a fleet
    node: Annotated[str, AfterValidator(check_name)] | None = None   # this host in member ids; default its host name
    workers: Annotated[int, Field(ge=1, le=64)] = 1   # monitor processes on this host (--workers)
    lease_s: Annotated[float, Field(ge=1, le=60)] = 3.0   # a silent zenoh link is dead after this: failover time
    handoff_s: PositiveFloat = 5.0       # a shard taking an actuator over waits this long for its holder


class HttpConfig(Section):
    listen: Annotated[str, AfterValidator(check_host_port)] = "127.0.0.1:8321"
    token: str | None = None             # bearer token of mutating calls; none = mutating calls refused
    token_file: str | None = None        # or a file holding it
    token_env: str | None = None         # or an environment variable holding it
    external_url: Url | None = None      # the URL users reach the monitor at (webhooks' externalURL, generatorURL)
    tls_cert: str | None = None          # PEM certificate: serve HTTPS
    tls_key: str | None = None           # its private key (PEM)

    @model_validator(mode="after")
    def _one_token(self):
        if sum(x is not None for x in (self.token, self.token_file, self.token_env)) > 1:
            raise ValueError("token: give one of token, token_file and token_env")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_key: give tls_cert and tls_key together")
        return self


class RecordConfig(Section):
    """``[record]``: the monitor also records what it receives (``piezowatch record``'s files)."""

    dir: str | None = None               # folder for the MCAP files; unset = no recording
    rotate_s: Annotated[float, Field(ge=1)] = 3600.0    # a new file every this many seconds, aligned
    queue_mb: Annotated[float, Field(ge=1)] = 256.0     # data waiting for the disk; past it the oldest is dropped
    flush_s: Annotated[float, Field(gt=0, le=1)] = 0.5  # chunk flushed (fsynced) this often: what a crash loses


class WebhookConfig(Section):
    """One ``[[webhook]]``; the delivery keys are those of ``monitor.alerts.WebhookConfig``."""

    url: Url
    name: str | None = None
    secret: str | None = None           # Standard Webhooks secret, whsec_<base64>
    secret_file: str | None = None      # or a file holding it
    secret_env: str | None = None       # or an environment variable holding it
    receiver: str | None = None
    group_by: list[str] | None = None
    timeout_s: PositiveFloat | None = None
    initial_backoff_s: PositiveFloat | None = None
    max_backoff_s: PositiveFloat | None = None
    jitter: Annotated[float, Field(ge=0, le=1)] | None = None
    max_attempts: Annotated[int, Field(ge=1)] | None = None
    retry_after_max_s: PositiveFloat | None = None
    headers: dict[str, str] | None = None

    @model_validator(mode="after")
    def _one_secret(self):
        given = sum(x is not None for x in (self.secret, self.secret_file, self.secret_env))
        if given > 1:
            raise ValueError("secret_file: give one of secret, secret_file and secret_env")
        if given == 0:
            raise ValueError("secret: a secret, secret_file or secret_env is required (Standard Webhooks signing)")
        return self


class AlertmanagerConfig(Section):
    url: Url
    name: str | None = None
    timeout_s: PositiveFloat | None = None
    resend_interval_s: PositiveFloat | None = None
    initial_backoff_s: PositiveFloat | None = None
    max_backoff_s: PositiveFloat | None = None
    jitter: Annotated[float, Field(ge=0, le=1)] | None = None


class CompensationActuator(Section):
    enabled: bool


class CompensationConfig(Section):
    """``[compensation]``: the keys of ``models.compensation`` (its docstring); unset = its defaults."""

    enabled: bool = False
    mode: Literal["ipp", "model"] = "ipp"
    fallback: Literal["hold", "nominal"] | None = None
    min_scale: PositiveFloat | None = None
    max_scale: PositiveFloat | None = None
    rate_per_s: PositiveFloat | None = None
    kp: Annotated[float, Field(ge=0)] | None = None
    ki: Annotated[float, Field(ge=0)] | None = None
    timeout_s: PositiveFloat | None = None
    capture_windows: Annotated[int, Field(ge=1)] | None = None
    keepalive_s: PositiveFloat | None = None
    probe_depth: Annotated[float, Field(ge=0, lt=0.5)] | None = None  # model mode's identification step; 0 = off
    probe_s: PositiveFloat | None = None
    probe_settle_s: PositiveFloat | None = None
    fault_rules: list[str] | None = None
    actuators: dict[ActuatorId, CompensationActuator] | None = None

    @model_validator(mode="after")
    def _bounds(self):
        lo, hi = self.min_scale, self.max_scale
        if (lo is not None and lo > 1) or (hi is not None and hi < 1) or (lo is not None and hi is not None and lo > hi):
            raise ValueError("min_scale: the scale bounds must satisfy 0 < min_scale <= 1 <= max_scale")
        return self


NonNegFloat = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(gt=0, lt=1)]
Count = Annotated[int, Field(ge=1)]
MainsHz = Annotated[list[PositiveFloat], Field(min_length=1)]


class FeaturesConfig(Section):
    """``[models.features]``: the keys of models/features.py ``DEFAULTS``."""

    mains_hz: MainsHz | None = None
    min_vpp_v: NonNegFloat | None = None
    steady_tol: PositiveFloat | None = None
    silent_frac: Fraction | None = None
    dropout_min_s: PositiveFloat | None = None
    spike_sigma: PositiveFloat | None = None


class StateModelConfig(Section):
    """``[models.state]``: the keys of models/state.py ``DEFAULTS``, and the capacitance's
    temperature coefficient (default the descriptor's ``ipp_temp_coeff_per_c``)."""

    mode: Literal["capacitance", "thesis"] | None = None
    cap_temp_coeff_per_c: PositiveFloat | None = None
    gate_sigma: PositiveFloat | None = None
    tail_sigma: PositiveFloat | None = None
    reject_ratio: Annotated[float, Field(gt=1)] | None = None
    model_error: NonNegFloat | None = None
    wear_sigma_per_sqrt_h: NonNegFloat | None = None
    restart_sigma: NonNegFloat | None = None
    meas_floor: PositiveFloat | None = None
    cold_rise_c: PositiveFloat | None = None
    known_sigma_c: PositiveFloat | None = None
    step_window_s: PositiveFloat | None = None
    overheat_horizon_s: PositiveFloat | None = None
    identified_sigma: PositiveFloat | None = None


class WearConfig(Section):
    """``[models.wear]``: the keys of models/prognostics.py ``DEFAULTS``."""

    end_of_life_frac: Fraction | None = None
    onset_t_sigma: PositiveFloat | None = None
    max_readings: Count | None = None


class InsulationConfig(Section):
    """``[models.insulation]``: the keys of models/insulation.py ``DEFAULTS``."""

    learn_windows: Count | None = None
    median_windows: Count | None = None
    dc_bias_frac: Fraction | None = None
    significance_sigma: PositiveFloat | None = None
    leak_halving_c: NonNegFloat | None = None          # 0: no temperature correction
    offset_max_v: PositiveFloat | None = None
    step_frac: PositiveFloat | None = None
    step_trend_ratio: Annotated[float, Field(ge=1)] | None = None


class StrokeConfig(Section):
    """``[models.stroke]``: the keys of models/stroke.py ``DEFAULTS``."""

    learn_windows: Count | None = None
    percentile: Annotated[float, Field(ge=0, lt=50)] | None = None


class DisplacementConfig(Section):
    """``[models.displacement]``: the keys of models/displacement.py ``DEFAULTS``."""

    prefer: list[Annotated[str, Field(pattern=r"^[a-z0-9_]{1,64}$")]] | None = None
    drift_tau_s: PositiveFloat | None = None
    valid_margin_frac: Annotated[float, Field(ge=0, le=1)] | None = None


class DynamicsConfig(Section):
    """``[models.dynamics]``: the keys of models/dynamics.py ``DEFAULTS``."""

    block_s: PositiveFloat | None = None
    learn: Count | None = None
    floor_f0_frac: Annotated[float, Field(ge=0, le=1)] | None = None
    floor_zeta_frac: Annotated[float, Field(ge=0, le=1)] | None = None
    max_harmonics: Count | None = None
    min_harmonics: Count | None = None


class FaultsConfig(Section):
    """``[models.faults]``: the keys of models/faults.py ``DEFAULTS``."""

    snr_min: PositiveFloat | None = None
    dropout_window_s: PositiveFloat | None = None
    driver_current_limit_a: PositiveFloat | None = None
    coercive_voltage_v: PositiveFloat | None = None
    saturation_frac: Fraction | None = None
    rail_frac: Fraction | None = None
    cap_step_threshold_frac: Annotated[float, Field(gt=-1, lt=0)] | None = None
    normal_ratio_min: Fraction | None = None
    normal_ratio_max: Annotated[float, Field(gt=1)] | None = None


class ImpactsConfig(Section):
    """``[models.impacts]``: the keys of models/impacts.py ``DEFAULTS``."""

    k_sigma: PositiveFloat | None = None
    merge_s: PositiveFloat | None = None
    min_sigma_a: NonNegFloat | None = None
    mains_hz: MainsHz | None = None
    dropout_guard_s: NonNegFloat | None = None


class ModelsConfig(Section):
    """``[models.<stage>]``: each stage's parameters, checked like every other section (a
    misspelt key would otherwise be read as no setting at all)."""

    features: FeaturesConfig = Field(default_factory=FeaturesConfig)
    state: StateModelConfig = Field(default_factory=StateModelConfig)
    wear: WearConfig = Field(default_factory=WearConfig)
    insulation: InsulationConfig = Field(default_factory=InsulationConfig)
    stroke: StrokeConfig = Field(default_factory=StrokeConfig)
    displacement: DisplacementConfig = Field(default_factory=DisplacementConfig)
    dynamics: DynamicsConfig = Field(default_factory=DynamicsConfig)
    faults: FaultsConfig = Field(default_factory=FaultsConfig)
    impacts: ImpactsConfig = Field(default_factory=ImpactsConfig)


class ActuatorConfig(Section):
    """Per-actuator defaults: the descriptor fields of docs/contract.md: Actuator descriptor."""

    site: str | None = None
    actuator: str | None = None
    kind: str | None = None
    capacitance_f: PositiveFloat | None = None
    rated_voltage_v: PositiveFloat | None = None
    curie_c: float | None = None
    max_temp_c: float | None = None
    ambient_c: float | None = None
    ipp_temp_coeff_per_c: float | None = None
    disp_temp_coeff_per_c: float | None = None
    thermal_tau_s: PositiveFloat | None = None
    d_eff_m_per_v: float | None = None
    d_eff_c_per_n: float | None = None
    coercive_voltage_v: PositiveFloat | None = None     # depolarisation risk: reverse field vs coercive field
    driver_current_limit_a: PositiveFloat | None = None  # driver_saturation: current clipping at this limit
    compensation: bool | None = None     # per-actuator switch of [compensation]


class Config(Section):
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    state: StateConfig = Field(default_factory=StateConfig)
    cluster: ClusterConfig = Field(default_factory=ClusterConfig)
    http: HttpConfig = Field(default_factory=HttpConfig)
    record: RecordConfig = Field(default_factory=RecordConfig)
    webhook: list[WebhookConfig] = Field(default_factory=list)
    alertmanager: list[AlertmanagerConfig] = Field(default_factory=list)
    compensation: CompensationConfig = Field(default_factory=CompensationConfig)
    actuators: dict[ActuatorId, ActuatorConfig] = Field(default_factory=dict)
    models: ModelsConfig = Field(default_factory=ModelsConfig)
    rules: dict[str, Any] = Field(default_factory=dict)
    source: str = Field(default="<defaults>", exclude=True)  # file it came from, for messages

    def models_config(self) -> dict[str, Any]:
        """``[models]`` plus ``[compensation]`` (as ``models.compensation``), for the pipeline."""
        stages = {name: keys for name, keys in self.models.model_dump(exclude_none=True).items() if keys}
        return {**stages, "compensation": self.compensation.model_dump(exclude_none=True)}

    def actuator_defaults(self) -> dict[str, dict[str, Any]]:
        """``{"site/actuator": {descriptor fields set in the config}}`` for the pipeline."""
        out = {}
        for aid, a in self.actuators.items():
            site, actuator = aid.split("/", 1)
            out[aid] = {"site": site, "actuator": actuator, **a.model_dump(exclude_none=True)}
        return out


def _key_path(loc: Sequence[Any]) -> str:
    path = ""
    for i, part in enumerate(loc):
        if i == 1 and loc[0] == "actuators":
            path += '."' + str(part) + '"'  # always quoted: the table names in TOML are
        elif isinstance(part, int):
            path += f"[{part}]"
        elif part == "[key]":
            continue  # a dict key's own error: the path already ends with the key
        elif re.fullmatch(r"[A-Za-z0-9_-]+", str(part)):
            path += ("." if path else "") + str(part)
        else:
            path += ("." if path else "") + '"' + str(part) + '"'
    return path


def _message(err: dict[str, Any]) -> str:
    kind, value = err["type"], err.get("input")
    if kind == "extra_forbidden":
        return "unknown key"
    if kind == "missing":
        return "required key is missing"
    if kind == "value_error":
        msg = str(err["ctx"]["error"]) if "ctx" in err else err["msg"]
        return msg
    msg = err["msg"][0].lower() + err["msg"][1:]
    return f"{msg}, got {value!r} ({type(value).__name__})"


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | os.PathLike | None = None, listen: Sequence[str] | None = None,
                connect: Sequence[str] | None = None,
                overrides: dict[str, Any] | None = None) -> Config:
    """Read and validate the configuration; raise :class:`ConfigError` (one line).

    ``path`` None means the contract's defaults. ``listen``/``connect`` (the
    command line's ``--listen``/``--connect``), when given, replace the file's
    ``zenoh.listen``/``zenoh.connect``; ``overrides`` is a nested dict merged
    over the file (tests and the demo use it). A value that came from the
    command line is named ``<command line>`` in the message.
    """
    source = os.fspath(path) if path is not None else "<defaults>"
    data: dict[str, Any] = {}
    if path is not None:
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except OSError as err:
            raise ConfigError(source, "", f"cannot read: {err.strerror or err}") from None
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(source, "", f"TOML syntax error: {err}") from None
        except UnicodeDecodeError as err:
            raise ConfigError(source, "", f"not UTF-8 text: {err}") from None
    cli: dict[str, Any] = {}
    if listen:
        cli.setdefault("zenoh", {})["listen"] = list(listen)
    if connect:
        cli.setdefault("zenoh", {})["connect"] = list(connect)
    merged = _merge(_merge(data, overrides or {}), cli)
    try:
        cfg = Config.model_validate(merged)
    except ValidationError as err:
        first = err.errors()[0]
        loc = first["loc"]
        where = source
        if cli and loc[:1] == ("zenoh",) and len(loc) > 1 and loc[1] in cli.get("zenoh", {}):
            where = "<command line>"
        key = _key_path(loc)
        if first["type"] == "value_error" and str(first.get("ctx", {}).get("error", "")).startswith(("connect:", "secret_file:", "secret:", "min_scale:", "token:", "tls_cert:", "tls_key:", "tls_ca:")):
            # model-level checks name their own key
            sub, _, msg = str(first["ctx"]["error"]).partition(": ")
            key, first = f"{key}.{sub}" if key else sub, {"type": "value_error", "msg": msg, "ctx": {"error": msg}}
        more = f" (and {err.error_count() - 1} more)" if err.error_count() > 1 else ""
        raise ConfigError(where, key, _message(first) + more) from None
    _check_delivery(cfg, source)
    _check_rules(cfg, source)
    _check_files(cfg, source)
    zenoh = _zenoh_file(cfg.zenoh, source)
    return cfg.model_copy(update={"source": source, "http": _resolve_token(cfg.http, source), "zenoh": zenoh})


def _check_files(cfg: Config, source: str) -> None:
    """Certificates, keys and the zenoh file must be readable now, not at the first connection."""
    for section, keys in (("zenoh", ("config_file", "tls_cert", "tls_key", "tls_ca")), ("http", ("tls_cert", "tls_key"))):
        for key in keys:
            path = getattr(getattr(cfg, section), key)
            if path is None:
                continue
            try:
                with open(path, "rb"):
                    pass
            except OSError as err:
                raise ConfigError(source, f"{section}.{key}", f"cannot read {path!r}: {err.strerror}") from None


def _zenoh_file(z: ZenohConfig, source: str) -> ZenohConfig:
    """``[zenoh] config_file`` parsed by zenoh itself (an error is one line now); the
    ``listen``/``connect`` endpoints it names apply where ``[zenoh]`` (or the command line)
    sets none; a file naming none keeps piezowatch's (loopback), not zenoh's all-interfaces default."""
    if z.config_file is None:
        return z
    import zenoh

    try:
        file_conf = zenoh.Config.from_file(z.config_file)
    except (zenoh.ZError, ValueError) as err:
        raise ConfigError(source, "zenoh.config_file", f"{z.config_file!r}: {str(err).splitlines()[0]}") from None
    update = {}
    defaults = zenoh.Config()
    for key in ("listen", "connect"):
        value = file_conf.get_json(f"{key}/endpoints")
        # zenoh's own default listens on every interface: only endpoints the file names count
        if key in z.model_fields_set or value == defaults.get_json(f"{key}/endpoints"):
            continue
        endpoints = json.loads(value)
        if isinstance(endpoints, dict):  # zenoh's per-mode form {"router": [...], "peer": [...]}
            endpoints = endpoints.get(z.mode, [])
        update[key] = [str(ep) for ep in endpoints]
    if z.mode == "client" and not (update.get("connect", z.connect)):
        raise ConfigError(source, "zenoh.connect", "a client needs at least one endpoint to connect to (scouting is off)")
    return z.model_copy(update=update)


def external_url(cfg: Config) -> str:
    """``[http] external_url``, else the HTTP listen address as a URL (a wildcard host
    replaced by this host's name, as Prometheus does); "" with the API off."""
    if cfg.http.external_url:
        return cfg.http.external_url.rstrip("/")
    if not cfg.http.listen:
        return ""
    host, _, port = cfg.http.listen.rpartition(":")
    host = host.strip("[]")
    if host in ("0.0.0.0", "::"):
        host = socket.getfqdn()
    scheme = "https" if cfg.http.tls_cert else "http"
    return f"{scheme}://{f'[{host}]' if ':' in host else host}:{port}"


def _resolve_token(http: HttpConfig, source: str) -> HttpConfig:
    """``http.token`` read from ``token_file`` or ``token_env`` when one of them is set."""
    if http.token_file is not None:
        try:
            with open(http.token_file, encoding="utf-8") as fh:
                token = fh.read().strip()
        except OSError as err:
            raise ConfigError(source, "http.token_file", f"cannot read {http.token_file!r}: {err.strerror}") from None
    elif http.token_env is not None:
        token = os.environ.get(http.token_env, "")
        if not token:
            raise ConfigError(source, "http.token_env", f"environment variable {http.token_env} is not set")
    else:
        return http
    if not token:
        raise ConfigError(source, "http.token_file", f"{http.token_file!r} is empty")
    return http.model_copy(update={"token": token})


def _check_rules(cfg: Config, source: str) -> None:
    """Compile the rule tables (fleet, and each actuator's overrides) so a typo in
    ``[rules]`` stops start-up instead of the first window."""
    from piezowatch.rules import engine

    acts = cfg.rules.get("actuators") or {}
    if not isinstance(acts, dict):
        raise ConfigError(source, "rules.actuators", "must be a table of \"<site>/<actuator>\" tables")
    for aid in [None, *acts]:
        key = "rules" if aid is None else f'rules.actuators."{aid}"'
        if aid is not None:
            try:
                check_actuator_id(aid)
            except ValueError as err:
                raise ConfigError(source, key, str(err)) from None
        try:
            engine.compile_rules(engine.rule_tables(cfg.rules, aid))
        except (engine.RuleError, TypeError, ValueError) as err:
            raise ConfigError(source, key, str(err)) from None


def _check_delivery(cfg: Config, source: str) -> None:
    """What only the alert service can judge (a secret that does not decode, a secret
    file that cannot be read, duplicate endpoint names) is checked now, not at the first alert."""
    from piezowatch.monitor.alerts import AlertmanagerConfig as AmConf, WebhookConfig as HookConf

    names: dict[str, str] = {}
    for section, items, conf in (("webhook", cfg.webhook, HookConf), ("alertmanager", cfg.alertmanager, AmConf)):
        for i, item in enumerate(items):
            key = f"{section}[{i}]"
            try:
                built = conf.from_dict(item.model_dump(exclude_none=True))
            except OSError as err:
                raise ConfigError(source, f"{key}.secret_file", f"cannot read {err.filename!r}: {err.strerror}") from None
            except ValueError as err:
                raise ConfigError(source, key, str(err)) from None
            if built.name in names:
                raise ConfigError(source, f"{key}.name", f"endpoint name {built.name!r} is already used by {names[built.name]}")
            names[built.name] = key


def delivery_kwargs(cfg: Config) -> dict[str, Any]:
    """``webhooks=``/``alertmanagers=``/``external_url=`` arguments of ``monitor.alerts.AlertService``."""
    return {"webhooks": [w.model_dump(exclude_none=True) for w in cfg.webhook],
            "alertmanagers": [a.model_dump(exclude_none=True) for a in cfg.alertmanager],
            "external_url": external_url(cfg)}
