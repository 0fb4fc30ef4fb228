"""Each service's settings as a typed Struct, and the one loader that fills it.

The Structs hold the defaults; the help texts of the flags read them from here. The layers,
lowest first: the defaults, the service's table of a TOML file (``--config``), PROPWATCH_<FIELD>
environment variables, then the flags that were given. Every layer is converted and checked
on its own, field by field, so a bad value is refused naming the setting and where it came
from; what the services get is plain, valid data.

An environment variable is always a string: a list is comma-separated (``otter-1,otter-2``), a
boolean is true/false, 1/0 or yes/no (any case), an empty value of an optional setting is
None, numbers are parsed as numbers.
"""

import contextlib
import os
import re
import socket
import tomllib
from collections.abc import Iterator, Mapping
from typing import Annotated, Any, TypeVar

import msgspec
import msgspec.inspect as mi

from schemas.keys import VESSEL_ID
from services.aggregator.alertmanager import RESEND_S
from services.alerting.rule import CRITICAL_LOSS, WARNING_LOSS
from services.estimator.limits import STEP_PERIOD_S, Positive, VesselLimits

# \A..\Z: msgspec searches the pattern, and "$" would let a trailing newline in
Id = Annotated[str, msgspec.Meta(pattern=rf"\A{VESSEL_ID.pattern}\Z")]
Seconds = Annotated[float, msgspec.Meta(ge=0)]
Url = Annotated[str, msgspec.Meta(pattern=r"\Ahttps?://[^\s/]+\S*\Z")]

ENV_PREFIX = "PROPWATCH_"
TRUE, FALSE = ("true", "1", "yes"), ("false", "0", "no")


def _worker_id() -> str:
    """Host name and pid, in the characters a worker key allows."""
    return re.sub(r"[^a-z0-9-]", "-", f"{socket.gethostname().lower()}-{os.getpid()}")


class EstimatorSettings(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    id: Id = msgspec.field(default_factory=_worker_id)  # the worker's id in propwatch/workers/<id>
    hulls: str | None = None  # directory of <vessel>.toml / default.toml hull files
    publish_period: Seconds = 1.0  # vessel seconds between estimates a vessel (0: one a fix)
    learn: Seconds = 0.0  # vessel seconds a hull is learned from when it has no file (0: off)
    # the estimator's own limits are the defaults: one place says what a vessel may cost
    max_fix_rate: Positive = VesselLimits().fix_rate_hz
    max_command_rate: Positive = VesselLimits().command_rate_hz
    current: bool = True  # judge each vessel in the water's current found from its turns (docs/design.md 3.1b)
    step_period: Seconds = STEP_PERIOD_S  # wall seconds between steps: longer, less CPU a fix, more latency


class AggregatorSettings(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    journal: str = "propwatch-alerts.sqlite"  # SQLite alert journal
    warning: float = WARNING_LOSS  # loss thresholds
    critical: float = CRITICAL_LOSS
    for_s: Seconds = 10.0  # vessel seconds above a threshold before firing
    clear_s: Seconds = 10.0  # vessel seconds below it (less the hysteresis) before resolving
    stale_s: Seconds = 10.0  # wall seconds without a fix before a vessel is stale
    link_lost_s: Seconds = 60.0  # wall seconds without a fix before link_lost is critical
    stalled_s: Seconds = 10.0  # wall seconds of fixes without an estimate before estimator_stalled
    silence: list[Id] = msgspec.field(default_factory=list)  # vessels under maintenance
    alertmanager: list[Url] = msgspec.field(default_factory=list)  # Alertmanager base URLs, e.g. http://am:9093
    alertmanager_resend_s: Annotated[float, msgspec.Meta(gt=0)] = RESEND_S  # wall seconds between re-sends


S = TypeVar("S", bound=msgspec.Struct)


def load_settings(
    cls: type[S], service: str, toml_path: str | None = None, flags: Mapping[str, Any] | None = None
) -> S:
    """defaults < [service] table of the TOML file < PROPWATCH_<FIELD> env vars < flags.

    ``flags`` may hold more than the settings (argparse's namespace, say): only the Struct's
    fields are read from it, and a flag left None was not given."""
    types = {f.name: f.type for f in msgspec.structs.fields(cls)}
    merged: dict[str, Any] = {}
    if toml_path:
        for name, value in _table(service, toml_path, types).items():
            with _naming(name, f"{toml_path} [{service}]"):  # TOML has types of its own: strict
                merged[name] = msgspec.convert(value, types[name])
    for name, type_ in types.items():
        var = ENV_PREFIX + name.upper()
        if var in os.environ:
            text = os.environ[var]
            with _naming(name, f"environment variable {var}={text!r}"):  # lax: numbers from strings
                merged[name] = msgspec.convert(_from_env(text, mi.type_info(type_)), type_, strict=False)
    for name, value in (flags or {}).items():
        if name in types and value is not None:
            with _naming(name, "a command-line flag"):
                merged[name] = msgspec.convert(value, types[name])
    return msgspec.convert(merged, cls)  # the defaults for what no layer set


def _table(service: str, toml_path: str, types: Mapping[str, Any]) -> dict[str, Any]:
    """The service's table of the file; every unknown key is named (a typo would be ignored)."""
    try:
        with open(toml_path, "rb") as f:
            table = tomllib.load(f).get(service, {})
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{toml_path}: {error}") from None
    if not isinstance(table, dict):
        raise ValueError(f"{toml_path}: [{service}] must be a table")
    unknown = set(table) - set(types)
    if unknown:
        raise ValueError(f"{toml_path}: unknown [{service}] settings: {', '.join(sorted(unknown))}")
    return table


@contextlib.contextmanager
def _naming(name: str, source: str) -> Iterator[None]:
    """A refused value names its setting and where it came from."""
    try:
        yield
    except msgspec.ValidationError as error:
        raise ValueError(f"setting {name} from {source}: {error}") from None


def _from_env(text: str, info: mi.Type) -> Any:
    """What msgspec's lax conversion would not make of a string: a list, yes/no, empty as None.
    Numbers and strings are left to it."""
    if isinstance(info, mi.UnionType) and any(isinstance(t, mi.NoneType) for t in info.types):
        if not text.strip():
            return None
        others = [t for t in info.types if not isinstance(t, mi.NoneType)]
        return _from_env(text, others[0]) if len(others) == 1 else text
    if isinstance(info, mi.ListType):
        return [item.strip() for item in text.split(",") if item.strip()]
    if isinstance(info, mi.BoolType):
        word = text.strip().lower()
        if word not in TRUE + FALSE:
            raise msgspec.ValidationError(f"expected one of {', '.join(TRUE + FALSE)} (any case)")
        return word in TRUE
    if isinstance(info, (mi.IntType, mi.FloatType)):
        return text.strip()
    return text
