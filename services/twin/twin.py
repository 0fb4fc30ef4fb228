"""The digital twin of vessels: feed it GNSS fixes, get the fault estimates (DESIGN 3).

A ``TwinGroup`` runs the twins of many vessels that share a model and tuning, as arrays over
the vessels of each batch: every fix is validated at the edge (a bad one is refused with a
counted reason and never reaches the filter), placed in its vessel's local North-East frame,
given its inputs (derived from GNSS, supplied, or the shafts' mean thrust under the propulsion
commands), and stepped in the group's ``AekfBank``; the estimates come back as columns. Each
vessel's state is one row of the group's columns (``services.twin.columns``). ``Twin`` is one
vessel's view of a group: its own, or a ``Fleet``'s.
"""

import functools
import math
import numbers
from collections import Counter
from dataclasses import dataclass, replace
from types import SimpleNamespace
from typing import Literal

import numba
import numpy as np

from services.twin.aekf import AekfBank, AekfConfig
from services.twin.checks import COMMAND_REASONS, FIX_REASONS, command_codes, fix_codes
from services.twin.columns import Columns
from services.twin.compiled import contiguous, stack_columns
from services.twin.current import CurrentConfig, current_columns, to_water_frame
from services.twin.geodesy import NedOrigin, geodetic_to_ne_m
from services.twin.inputs import InputConfig, input_columns, saturate, update_inputs
from services.twin.isolation import kinematic_side_losses
from services.twin.models import MODELS, OtterModel
from services.twin.otter_params import OtterParams
from services.twin.shafts import fix_shafts, set_command, shaft_columns
from services.twin.thrust import SIDES

Status = Literal["warming_up", "ok", "no_excitation", "reset", "hull_out_of_range", "current_unknown"]

# A course held below the COG speed floor is no measurement: the fix adds this variance to the
# course row (rad^2; an innovation is wrapped into (-pi, pi], so its weight is nil) rather than
# dropping the row, which would change the program's shape per fix.
HELD_COURSE_VAR_RAD2 = 1e4
# Beyond the speeds its hull was learned at (by more than this), the surge drag is extrapolated:
# a mismatch there reads as a common loss, so the common loss is not judged (``hull_out_of_range``).
HULL_SPEED_MARGIN_MPS = 0.15

# Tuning at GNSS rates (DESIGN 3.3b): R from receiver noise (1 m, 0.05 m/s, 1 deg), Q small,
# lambda 0.985 per 0.2 s (a memory of ~13 s at any rate), no online adaptation (it lets R grow
# without bound). A direction counts as excited when it would hold theta to a 1-sigma of about
# 0.25 (level 1 / (2 * 0.25^2)).
_GNSS_R = (1.0, 1.0, 0.05**2, math.radians(1.0) ** 2)
TUNING = {
    "kinematic": AekfConfig(
        q0=(1e-2, 1e-2, 1e-4, 1e-4), r0=_GNSS_R, lam=0.985, lam_dt_s=0.2, adapt=1.0, excitation_min=8.0
    ),
    "otter": AekfConfig(
        q0=(1e-2, 1e-2, 1e-4, 1e-4, 1e-4), r0=_GNSS_R, lam=0.985, lam_dt_s=0.2, adapt=1.0, excitation_min=8.0
    ),
}


class FixRejected(ValueError):
    """A fix that never reached the filter; ``reason`` is the counted key."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True, slots=True)
class TwinConfig:
    model: str = "kinematic"
    aekf: AekfConfig | None = None  # None: TUNING[model]
    inputs: InputConfig = InputConfig()
    current: CurrentConfig = CurrentConfig()  # the water's current, from the turns (services.twin.current)
    hull: OtterParams = OtterParams()  # the otter model's parameters (book values or learned)
    origin: NedOrigin | None = None  # None: the first fix
    flat_earth: bool = False  # the paper's eqs 27-28 instead of WGS-84 (with origin=None)
    warmup_fixes: int = 3  # fixes after a (re)start before the estimate counts (the inputs need 3)
    warmup_s: float = 15.0  # and vessel seconds: about one forgetting window (1 / (1 - 0.985) fixes at 5 Hz)
    # A propeller's estimate is judged once the information the filter holds on it pins its
    # loss to this 1-sigma, whatever the last step showed (a vessel crawling with a dead
    # propeller excites little, yet what it learned before still holds: the guard keeps it).
    trust_std: float = 0.1

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"unknown model {self.model!r}; known: {', '.join(MODELS)}")

    @property
    def tuning(self) -> AekfConfig:
        return self.aekf or TUNING[self.model]


@dataclass(frozen=True, slots=True)
class Estimate:
    t_s: float
    model: str
    status: Status
    state: dict[str, float]
    theta: dict[str, float]
    theta_std: dict[str, float]
    excitation: dict[str, float]  # smoothed information level per theta direction
    excited: dict[str, bool]  # whether this fix let the direction be seen at all
    inputs: dict[str, float]
    low_speed: bool  # below the COG speed floor: course held
    loss: dict[str, float]  # per propeller ("port", "stbd"); theta itself for the otter model
    loss_std: dict[str, float]
    side_excited: dict[str, bool]  # judged: the filter pins that propeller's loss (TwinConfig.trust_std)
    side_excitation: dict[str, float]  # smoothed excitation per propeller (see Twin.side_excitation)


# FedFixes codes
STATUSES: tuple[Status, ...] = ("warming_up", "ok", "no_excitation", "reset", "hull_out_of_range", "current_unknown")
HULL_FIELDS = OtterParams.__struct_fields__
CURRENT_NAMES = ("current_north_mps", "current_east_mps")


@dataclass(frozen=True)
class FedFixes:
    """What a batch of fixes gave, as columns. ``reason[i]`` is None for an accepted fix, else
    why it was refused (``detail[i]`` says more); the other arrays have a row per accepted
    fix, in batch order (``accepted`` are their batch indices)."""

    model: object
    reason: list
    detail: dict
    accepted: np.ndarray
    t_s: np.ndarray
    status: np.ndarray  # codes into STATUSES
    x: np.ndarray
    theta: np.ndarray
    theta_std: np.ndarray
    excitation: np.ndarray
    excited: np.ndarray
    u: np.ndarray
    low_speed: np.ndarray
    loss: np.ndarray  # (k, 2): port, stbd
    loss_std: np.ndarray
    side_excited: np.ndarray
    side_excitation: np.ndarray
    current: np.ndarray  # (k, 2): the water's current the fix was judged in, north and east, m/s

    def states(self, rows) -> list[dict[str, float]]:
        """The filter's state (in the water's frame) and the current, by name, for accepted fixes ``rows``."""
        names = (*self.model.state_names, *CURRENT_NAMES)
        return [dict(zip(names, x + c)) for x, c in zip(self.x[rows].tolist(), self.current[rows].tolist())]

    def rejection(self, i: int) -> FixRejected:
        return FixRejected(self.reason[i], self.detail[i])

    def estimate(self, j: int) -> Estimate:
        """Accepted fix j (of ``accepted``) as an Estimate."""
        m = self.model
        names = m.theta_names
        return Estimate(
            t_s=float(self.t_s[j]),
            model=m.name,
            status=STATUSES[self.status[j]],
            state=self.states([j])[0],
            theta=dict(zip(names, self.theta[j].tolist())),
            theta_std=dict(zip(names, self.theta_std[j].tolist())),
            excitation=dict(zip(names, self.excitation[j].tolist())),
            excited=dict(zip(names, self.excited[j].tolist())),
            inputs=dict(zip(m.input_names, self.u[j].tolist())),
            low_speed=bool(self.low_speed[j]),
            loss=dict(zip(SIDES, self.loss[j].tolist())),
            loss_std=dict(zip(SIDES, self.loss_std[j].tolist())),
            side_excited=dict(zip(SIDES, self.side_excited[j].tolist())),
            side_excitation=dict(zip(SIDES, self.side_excitation[j].tolist())),
        )


@functools.lru_cache(maxsize=1024)
def group_key(config: TwinConfig) -> TwinConfig:
    """What vessels must share to run in one group: all of the config but hull and origin,
    which are per vessel."""
    return replace(config, hull=OtterParams(), origin=None)


class TwinGroup:
    """The twins of vessels sharing a model and tuning (``group_key``), in the slots of one
    ``AekfBank``; ``feed`` and ``command`` take their rows in order, a slot as often as it has
    fixes."""

    def __init__(self, config: TwinConfig, capacity: int = 64) -> None:
        self.config = group_key(config)
        self.bank = AekfBank(MODELS[config.model](), config.tuning, capacity=capacity)
        self.model = self.bank.model
        self.otter = isinstance(self.model, OtterModel)
        names = self.model.state_names
        r = np.broadcast_to(np.asarray(self.config.tuning.r0, dtype=float), (self.bank.m,))
        self._course_row = names.index("course_rad")
        self._speed_var, self._course_var = float(r[names.index("speed_mps")]), float(r[self._course_row])
        self.rejections: list[Counter] = []  # per slot
        self.inputs, self.shafts, self.current = input_columns(), shaft_columns(), current_columns()
        self.cols = Columns(
            t_last=(np.nan, float),
            behind=(0, np.int64),
            fixes_since_start=(0, np.int64),
            t_start=(-np.inf, float),
            resets=(0, np.int64),
            clock_restarts=(0, np.int64),
            lat0=(np.nan, float),
            lon0=(np.nan, float),
            h0=(0.0, float),
            hull=(0.0, float, len(HULL_FIELDS)),
        )
        self._grow()

    def _grow(self) -> None:
        capacity = len(self.bank.active)
        for cols in (self.cols, self.inputs, self.shafts, self.current):
            cols.grow(capacity)
        self.rejections += [Counter() for _ in range(capacity - len(self.rejections))]

    def add(self, hull: OtterParams, origin: NedOrigin | None = None, theta0=None) -> int:
        """A vessel's slot, fresh (``theta0`` warm-starts its fault estimate)."""
        slot = self.bank.add(
            np.zeros(self.bank.m), theta0=theta0, hull=self.model.params_row(hull) if self.otter else None
        )
        self._grow()
        for cols in (self.cols, self.inputs, self.shafts, self.current):
            cols.clear(slot)
        self.rejections[slot] = Counter()
        self.cols.hull[slot] = [getattr(hull, name) for name in HULL_FIELDS]
        if origin is not None:
            self.cols.lat0[slot], self.cols.lon0[slot], self.cols.h0[slot] = (
                origin.lat0_deg,
                origin.lon0_deg,
                origin.h0_m,
            )
        return slot

    def remove(self, slot: int) -> None:
        self.bank.remove(slot)

    def origin(self, slot: int) -> NedOrigin | None:
        cols = self.cols
        if math.isnan(cols.lat0[slot]):
            return None
        return NedOrigin(float(cols.lat0[slot]), float(cols.lon0[slot]), float(cols.h0[slot]), self.config.flat_earth)

    def _hull(self, slots: np.ndarray) -> SimpleNamespace:
        return SimpleNamespace(**dict(zip(HULL_FIELDS, self.cols.hull[slots].T)))

    def _refuse(self, slots, code, names, detail_of) -> tuple[list, dict]:
        """Count the refusals (code > 0: names[code - 1]); (reason per row, detail per refused row)."""
        reasons, details = [None] * len(slots), {}
        for i in np.flatnonzero(code).tolist():
            reasons[i] = names[code[i] - 1]
            self.rejections[slots[i]][reasons[i]] += 1
            details[i] = detail_of(i)
        return reasons, details

    def command(self, slots: np.ndarray, t_s: np.ndarray, rpm: np.ndarray, rpm_meas: np.ndarray | None = None) -> list:
        """Propulsion commands (commanded shaft speeds, (k, 2) rpm) in force from t_s on, with
        the measured shaft speeds where the vessel reports them (``rpm_meas``, NaN where not);
        returns None per accepted row, the counted reason per refused one."""
        k = len(slots)
        slots, t_s, rpm = contiguous(slots, np.intp), contiguous(t_s), contiguous(rpm)
        meas = np.full((k, 2), np.nan) if rpm_meas is None else contiguous(rpm_meas)
        code = np.empty(k, np.int64)
        command_codes(slots, t_s, rpm, meas, self.cols.t_last, code)
        reasons, _ = self._refuse(slots, code, COMMAND_REASONS, lambda i: f"command ({t_s[i]}, {rpm[i].tolist()})")
        if any(reasons):
            ok = code == 0
            slots, t_s, rpm, meas = slots[ok], t_s[ok], rpm[ok], meas[ok]
        set_command(self.shafts, slots, t_s, rpm, self._hull(slots), meas)
        return reasons

    def feed(self, slots, t_s, lat_deg, lon_deg, sog_mps, cog_deg, inputs=None, commands=None) -> FedFixes:
        """Fixes (receiver time, WGS-84 position, speed and course over ground), a row each,
        taken in row order: a vessel may have several, each after its last (a whole log in one
        call). ``inputs`` = (values (k, 2), given (k,))
        overrides the kinematic model's GNSS-derived (a, r); ``commands`` = (rpm (k, 2), given
        (k,)[, measured (k, 2)]) is the propulsion command in force from a fix on, with the
        shaft speeds the vessel measured then (NaN where not)."""
        commands = _commands(commands, len(slots))
        code, restart, dt = self._validate(slots, t_s, lat_deg, lon_deg, sog_mps, cog_deg, inputs, commands)
        reasons, details = self._refuse(
            slots,
            code,
            FIX_REASONS,
            lambda i: f"fix at t_s {t_s[i]} ({lat_deg[i]}, {lon_deg[i]}, {sog_mps[i]} m/s, {cog_deg[i]} deg)",
        )
        ok = np.flatnonzero(code == 0)
        s, t, restart, dt = slots[ok], t_s[ok], restart[ok], dt[ok]
        cols, cfg, hull = self.cols, self.config, self._hull(s)
        if restart.any():
            np.add.at(cols.clock_restarts, s[restart], 1)  # an event, not a refusal: the fix is taken
        lat, lon = lat_deg[ok], lon_deg[ok]
        self._set_origins(s, lat, lon)
        north, east = geodetic_to_ne_m(lat, lon, cols.lat0[s], cols.lon0[s], cols.h0[s], cfg.flat_earth)
        thrust = fix_shafts(self.shafts, s, t, hull, self.otter, restart, tuple(c[ok] for c in commands))
        # judged in the water's frame: speed and course through the water, positions less the drift
        north, east, speed, course_rad, current, current_unknown = to_water_frame(
            *(self.current, s, t, north, east, sog_mps[ok], np.radians(cog_deg[ok])),
            *(thrust if self.otter else None, hull),
            *(cfg.current, cfg.inputs.min_speed_mps),
        )
        a, r, course, low_speed, started = update_inputs(self.inputs, s, t, speed, course_rad, cfg.inputs, restart)
        u = (
            thrust
            if self.otter
            else self._gnss_inputs(a, r, None if inputs is None else (inputs[0][ok], inputs[1][ok]))
        )
        r_extra = np.zeros((len(s), self.bank.m))
        r_extra[:, self._course_row] = self._course_extra_var(speed, low_speed)
        y = stack_columns((north, east, speed, course))
        water = (current, current_unknown)
        return self._finish(reasons, details, ok, s, t, y, u, dt, r_extra, low_speed, started, hull, water)

    def _set_origins(self, s, lat_deg, lon_deg) -> None:
        """A vessel without an origin takes its first fix's position."""
        cols = self.cols
        new = np.isnan(cols.lat0[s])
        if new.any():
            first, at = np.unique(s[new], return_index=True)
            cols.lat0[first], cols.lon0[first] = lat_deg[new][at], lon_deg[new][at]

    def _validate(self, slots, t_s, lat_deg, lon_deg, sog_mps, cog_deg, inputs, commands):
        """Code into FIX_REASONS per row (0: accepted; services.twin.checks), whether the fix
        restarts its vessel's clock, and the time since its vessel's last fix (``commands`` as
        ``_commands`` gives them). A fix that
        restarts its vessel's clock restarts its inputs and shafts too; the filter restarts
        its state on it, and what it learned of the faults stays."""
        k = len(slots)
        no = np.zeros(k, bool)
        fix = stack_columns((t_s, lat_deg, lon_deg, sog_mps, cog_deg))
        codes, restart, dt = np.empty(k, np.int64), np.empty(k, bool), np.full(k, np.nan)
        given_inputs, values = (no, fix[:, :2]) if inputs is None else (inputs[1], np.asarray(inputs[0], dtype=float))
        rpm, given, meas = commands
        cols = self.cols
        fix_codes(
            *(contiguous(slots, np.intp), fix, contiguous(given_inputs, bool), contiguous(values)),
            *(contiguous(given, bool), contiguous(rpm), contiguous(meas), self.otter),
            *(self.shafts.commanded.copy(), cols.t_last, cols.behind, codes, restart, dt),
        )
        return codes, restart, dt

    def _gnss_inputs(self, a, r, inputs) -> np.ndarray:
        """The kinematic model's u for the steps that end at these fixes: the GNSS-derived (a, r),
        or the supplied inputs where given."""
        u = stack_columns((a, r))
        if inputs is None:
            return u
        cfg = self.config.inputs  # supplied inputs are saturated like derived ones (eqs 7-8)
        supplied = saturate(inputs[0], np.array([cfg.a_max_mps2, cfg.r_max_radps]))
        return np.where(inputs[1][:, None], supplied, u)

    def _finish(self, reasons, details, ok, s, t, y, u, dt, r_extra, low_speed, started, hull, water) -> FedFixes:
        """Step the fixes that continue a history, restart the others, and gather every
        accepted fix's estimate; ``water``: the current each was judged in, and whether it is
        still unknown where it matters (to_water_frame)."""
        current, current_unknown = water
        bank, cols, cfg = self.bank, self.cols, self.config
        result = bank.step(s, y, u, dt, r_extra, restart=started)
        if result.reset.any():
            np.add.at(cols.resets, s[result.reset], 1)
        theta, std, level = result.theta, result.theta_std, result.excitation
        if self.otter:
            loss, loss_std, seen = theta, std, np.ones(theta.shape, bool)
        else:
            loss, loss_std, seen = self._kinematic_losses(theta, std, u, result.x[:, 2], hull)
        status, judged = np.empty(len(s), np.int64), np.empty(theta.shape, bool)
        _judge_rows(
            *(s, t, started, result.reset, result.frozen, low_speed, current_unknown, contiguous(y[:, 2])),
            *(contiguous(hull.u_min_mps), contiguous(hull.u_max_mps), std),
            *(cfg.trust_std, not self.otter, cols.fixes_since_start, cols.t_start, cfg.warmup_fixes, cfg.warmup_s),
            *(status, judged),
        )
        return FedFixes(
            model=self.model,
            reason=reasons,
            detail=details,
            accepted=ok,
            t_s=t,
            status=status,
            x=result.x,
            theta=theta,
            theta_std=std,
            excitation=level,
            excited=result.excited,
            u=u,
            low_speed=low_speed,
            loss=loss,
            loss_std=loss_std,
            side_excited=seen & judged,
            side_excitation=self.side_excitation(level),
            current=current,
        )

    def side_excitation(self, level: np.ndarray) -> np.ndarray:
        """Smoothed excitation per propeller, (k, 2), from the per-direction levels (k, p):
        theta's own for the otter model; for the kinematic model both sides rest on both
        directions, so the weaker one."""
        return level if self.otter else np.repeat(level.min(axis=1)[:, None], 2, axis=1)

    def _course_extra_var(self, sog_mps, low_speed) -> np.ndarray:
        """What each fix adds to the course row's variance: a receiver's COG is the direction of
        the velocity its SOG is the length of, so its error is about the SOG error over the speed
        (R's speed sigma / SOG, rad): above R's own course variance at speeds below ~3 m/s, and
        HELD_COURSE_VAR_RAD2 once the course is held."""
        floor = max(self.config.inputs.min_speed_mps, 1e-3)
        from_speed = np.maximum(self._speed_var / np.maximum(sog_mps, floor) ** 2 - self._course_var, 0.0)
        return np.where(low_speed, HELD_COURSE_VAR_RAD2, from_speed)

    @staticmethod
    def _kinematic_losses(theta, std, u, speed, hull):
        """(loss, loss_std, seen), each (k, 2), from theta and its 1-sigma ``std``."""

        def losses(th_a, th_r):
            port, stbd, port_seen, stbd_seen = kinematic_side_losses(th_a, th_r, u[:, 0], u[:, 1], speed, hull)
            return np.stack([port, stbd], axis=1), np.stack([port_seen, stbd_seen], axis=1)

        loss, seen = losses(theta[:, 0], theta[:, 1])
        spread_a = losses(theta[:, 0] + std[:, 0], theta[:, 1])[0] - loss
        spread_r = losses(theta[:, 0], theta[:, 1] + std[:, 1])[0] - loss
        return loss, np.sqrt(spread_a**2 + spread_r**2), seen  # first-order propagation of theta's 1-sigma


@numba.njit(cache=True)
def _judge_rows(
    slots,
    t_s,
    started,
    reset,
    frozen,
    low_speed,
    current_unknown,
    sog_mps,
    u_min_mps,
    u_max_mps,
    theta_std,
    trust_std,
    all_sides,
    fixes_since_start,
    t_start,
    warmup_fixes,
    warmup_s,
    status,
    judged,
):
    """Per fix in row order: its vessel's fixes and time since its history (re)started, its
    status (into STATUSES) and, per theta direction, whether its estimate is judged.

    warming_up on a (re)start and until both warm-up counts are reached; reset when the step
    went non-finite; hull_out_of_range when the measured SOG, as the range was learned on, is
    beyond the hull's speeds (a hull used far outside its range can drive the filter's speed
    state anywhere: seen, 0.6 m/s in the state at 1.5 m/s SOG); current_unknown when the vessel
    turns through a current its fit has not yet pinned (the weave moves both losses with it, so
    the common loss is not judged; services.twin.current); no_excitation when the filter
    froze theta or the course is held; else ok. A stepped fix is judged where theta is pinned
    (std within ``trust_std``): the otter's theta is the propellers'; both sides of the
    kinematic model (``all_sides``) rest on both of its directions, so on all of them (its
    loss_std, propagated through the mapping, is small wherever the mapping ignores theta, which
    is no knowledge of it)."""
    for i in range(slots.shape[0]):
        s = slots[i]
        if started[i] or reset[i]:
            fixes_since_start[s], t_start[s] = 1, t_s[i]
        else:
            fixes_since_start[s] += 1
        warm = fixes_since_start[s] >= warmup_fixes and t_s[i] - t_start[s] >= warmup_s
        if started[i]:
            status[i] = 0
        elif reset[i]:
            status[i] = 3
        elif not warm:
            status[i] = 0
        elif sog_mps[i] < u_min_mps[i] - HULL_SPEED_MARGIN_MPS or sog_mps[i] > u_max_mps[i] + HULL_SPEED_MARGIN_MPS:
            status[i] = 4
        elif current_unknown[i]:
            status[i] = 5
        elif frozen[i] or low_speed[i]:
            status[i] = 2
        else:
            status[i] = 1
        stepped = status[i] == 1 or status[i] == 2 or status[i] >= 4
        pinned = True
        for j in range(theta_std.shape[1]):
            pinned = pinned and theta_std[i, j] <= trust_std
        for j in range(theta_std.shape[1]):
            judged[i, j] = stepped and (pinned if all_sides else theta_std[i, j] <= trust_std)


def _commands(commands, k: int) -> tuple:
    """``feed``'s commands for k fixes as (rpm (k, 2), given (k,), measured (k, 2)): none given
    when None, NaN where no shaft speed was measured."""
    if commands is None:
        return np.zeros((k, 2)), np.zeros(k, bool), np.full((k, 2), np.nan)
    rpm, given, *meas = commands
    measured = meas[0] if meas and meas[0] is not None else np.full((k, 2), np.nan)
    return np.asarray(rpm, dtype=float), np.asarray(given, dtype=bool), np.asarray(measured, dtype=float)


def _numbers(values) -> bool:
    return all(isinstance(v, numbers.Real) for v in values)


class Twin:
    """A single vessel's twin: its own group, or its slot in a ``Fleet``'s (``group``).
    ``rejections`` counts refused fixes and commands by reason.

    Inputs per model: ``kinematic`` derives (a, r) from the fixes unless ``inputs`` gives them;
    ``otter`` turns propulsion commands (rpm) into thrusts through the thrust law and the shaft
    lag. A command applies from its time on: it comes with a fix (``commands=``) or on its own
    (``command()``), and each step uses the mean thrust of the shafts since the previous fix.
    """

    def __init__(self, config: TwinConfig = TwinConfig(), theta0=None, group: TwinGroup | None = None) -> None:
        if group is None:
            group = TwinGroup(config, capacity=1)
        elif group.config != group_key(config):
            raise ValueError("a shared group must run this twin's model and tuning")
        self.config, self.group, self.bank, self.model = config, group, group.bank, group.model
        self.slot: int | None = group.add(config.hull, config.origin, theta0)

    def _row(self) -> int:
        if self.slot is None:
            raise ValueError("this twin was released: its slot may be another vessel's now")
        return self.slot

    def _rows(self) -> np.ndarray:
        return np.array([self._row()], dtype=np.intp)

    @property
    def rejections(self) -> Counter:
        return self.group.rejections[self._row()]

    @property
    def resets(self) -> int:
        return int(self.group.cols.resets[self._row()])

    @property
    def clock_restarts(self) -> int:
        return int(self.group.cols.clock_restarts[self._row()])

    @property
    def origin(self) -> NedOrigin | None:
        return self.group.origin(self._row())

    def release(self) -> None:
        """Give the vessel's slot back to a shared group (the vessel moved to another worker);
        the twin is done with (read its counts before)."""
        self.group.remove(self._row())
        self.slot = None

    def _refuse(self, reason: str, detail: str):
        self.rejections[reason] += 1
        raise FixRejected(reason, detail)

    def command(
        self,
        t_s: float,
        port_rpm_cmd: float,
        stbd_rpm_cmd: float,
        port_rpm_meas: float | None = None,
        stbd_rpm_meas: float | None = None,
    ) -> None:
        """A propulsion command (commanded shaft speeds, rpm) in force from t_s on, with the
        measured shaft speeds where known; raises FixRejected."""
        if not _numbers((t_s, port_rpm_cmd, stbd_rpm_cmd)) or not _numbers(
            m for m in (port_rpm_meas, stbd_rpm_meas) if m is not None
        ):
            self._refuse(
                "bad_command",
                f"need numbers (t_s, port_rpm_cmd, stbd_rpm_cmd), got {(t_s, port_rpm_cmd, stbd_rpm_cmd)}",
            )
        rpm = np.array([[port_rpm_cmd, stbd_rpm_cmd]], dtype=float)
        meas = np.array([[np.nan if m is None else m for m in (port_rpm_meas, stbd_rpm_meas)]], dtype=float)
        reason = self.group.command(self._rows(), np.array([t_s], dtype=float), rpm, meas)[0]
        if reason is not None:
            raise FixRejected(reason, f"command ({t_s}, {port_rpm_cmd}, {stbd_rpm_cmd})")

    def feed(self, t_s, lat_deg, lon_deg, sog_mps, cog_deg, inputs=None, commands=None) -> Estimate:
        """Add a fix (receiver time, WGS-84 position, speed and course over ground); raises
        FixRejected. ``inputs`` overrides the kinematic model's GNSS-derived (a, r); ``commands``
        is the propulsion command (port, stbd rpm) in force from this fix on."""
        values = (t_s, lat_deg, lon_deg, sog_mps, cog_deg)
        if not _numbers(values):
            self._refuse("non_finite", f"fix values must be finite numbers, got {values}")
        if inputs is not None and (len(inputs) != len(self.model.input_names) or not _numbers(inputs)):
            self._refuse("bad_inputs", f"need finite {self.model.input_names}, got {inputs}")
        if commands is not None and (len(commands) != 2 or not _numbers(commands)):
            self._refuse("bad_command", f"need finite (port_rpm_cmd, stbd_rpm_cmd), got {commands}")
        given = np.ones(1, bool)
        fed = self.group.feed(
            self._rows(),
            *(np.array([v], dtype=float) for v in values),
            inputs=None if inputs is None else (np.array([inputs], dtype=float), given),
            commands=None if commands is None else (np.array([commands], dtype=float), given),
        )
        if fed.reason[0] is not None:
            raise fed.rejection(0)
        return fed.estimate(0)

    def side_excitation(self) -> dict[str, float]:
        """Smoothed excitation per propeller (see ``TwinGroup.side_excitation``)."""
        level = self.bank.excitation[self._row()]
        return dict(zip(SIDES, self.group.side_excitation(level[None, :])[0].tolist()))
