"""One vessel's digital twin: feed it GNSS fixes, get the fault estimate (DESIGN 3).

The facade validates each fix at the edge (a bad one raises ``FixRejected`` with a counted
reason and never reaches the filter), places it in the vessel's local North-East frame,
derives the inputs from GNSS when none are given, and steps an ``AekfBank`` slot.
"""

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from services.twin.aekf import AekfBank, AekfConfig
from services.twin.geodesy import NedOrigin
from services.twin.isolation import kinematic_side_losses
from services.twin.inputs import GnssInputEstimator, InputConfig, saturate
from services.twin.models import MODELS, OtterModel
from services.twin.otter_params import OtterParams
from services.twin.scenarios import SIDES
from services.twin.thrust import RPM_PER_RADPS, shaft_lag_mean, thrust_n

Status = Literal["warming_up", "ok", "no_excitation", "reset"]

MAX_SOG_MPS = 30.0
MAX_RPM = 3000.0  # a command beyond this is garbage, not a fast motor (the Otter saturates ~993)
CLOCK_RESTART_AFTER = 25  # fixes in a row older than the last: the clock moved back, start over
MAX_COMMAND_LEAD_S = 60.0  # a command dated further ahead of the newest fix is garbage
# No receiver resolves time finer than this; closer fixes are one instant (and a gap near 1e-154
# s would underflow the inputs' backward difference, which divides by the gap squared).
MIN_FIX_GAP_S = 1e-6

# Tuning at GNSS rates (DESIGN 3.3b): R from receiver noise (1 m, 0.05 m/s, 1 deg), Q small,
# lambda 0.985, no online adaptation (it lets R grow without bound). A direction counts as
# excited when it would hold theta to a 1-sigma of about 0.25 (level 1 / (2 * 0.25^2)).
_GNSS_R = (1.0, 1.0, 0.05**2, math.radians(1.0) ** 2)
TUNING = {
    "kinematic": AekfConfig(q0=(1e-2, 1e-2, 1e-4, 1e-4), r0=_GNSS_R, lam=0.985, adapt=1.0, excitation_min=8.0),
    "otter": AekfConfig(q0=(1e-2, 1e-2, 1e-4, 1e-4, 1e-4), r0=_GNSS_R, lam=0.985, adapt=1.0, excitation_min=8.0),
}


def _all_finite(values) -> bool:
    try:
        return all(math.isfinite(v) for v in values)
    except TypeError:  # not a number at all
        return False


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
    hull: OtterParams = OtterParams()  # the otter model's parameters (book values or learned)
    origin: NedOrigin | None = None  # None: the first fix
    flat_earth: bool = False  # the paper's eqs 27-28 instead of WGS-84 (with origin=None)
    warmup_fixes: int = 3  # fixes after a (re)start before the estimate counts (the inputs need 3)
    warmup_s: float = 15.0  # and vessel seconds: about one forgetting window (1 / (1 - 0.985) fixes at 5 Hz)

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
    side_excited: dict[str, bool]  # enough recent excitation to judge that propeller
    side_excitation: dict[str, float]  # smoothed excitation per propeller (see Twin.side_excitation)


@dataclass(frozen=True, slots=True)
class PendingFix:
    """A validated fix on its way through the filter."""

    twin: "Twin"
    t_s: float
    y: np.ndarray
    u: np.ndarray
    dt_s: float
    low_speed: bool
    needs_step: bool  # False on a (re)start: the fix initialises the state instead


@dataclass
class Twin:
    """A single vessel's twin. ``rejections`` counts refused fixes by reason.

    Inputs per model: ``kinematic`` derives (a, r) from the fixes unless ``inputs`` gives them;
    ``otter`` turns propulsion commands (rpm) into thrusts through the thrust law and the shaft
    lag. A command applies from its time on: it comes with a fix (``commands=``) or on its own
    (``command()``), and each step uses the mean thrust of the shafts since the previous fix.
    """

    config: TwinConfig = field(default_factory=TwinConfig)
    rejections: Counter = field(default_factory=Counter)
    resets: int = 0
    bank: AekfBank | None = None  # shared with other vessels of the same model and tuning
    theta0: tuple[float, ...] | None = None  # warm start (the last estimate another worker published)

    def __post_init__(self) -> None:
        if self.bank is None:
            self.bank = AekfBank(MODELS[self.config.model](), self.config.tuning, capacity=1)
        elif self.bank.model.name != self.config.model or self.bank.config != self.config.tuning:
            raise ValueError("a shared bank must run this twin's model and tuning")
        self.model = self.bank.model
        self._inputs = GnssInputEstimator(self.config.inputs)
        self._origin = self.config.origin
        self._slot: int | None = None
        self._t_last: float | None = None
        self._fixes_since_start = 0
        self._t_start = -math.inf  # vessel time of the last (re)start
        self._behind = 0  # fixes in a row older than the last
        self._n_cmd: np.ndarray | None = None  # the shaft command in force (port, stbd), rad/s
        self._shaft_radps = np.zeros(2)  # the shafts' speed at _t_shaft
        self._t_shaft = -math.inf
        self._thrust_sum, self._thrust_time_s = np.zeros(2), 0.0  # thrust integral since the last fix

    @property
    def origin(self) -> NedOrigin | None:
        return self._origin

    def command(self, t_s: float, port_rpm_cmd: float, stbd_rpm_cmd: float) -> None:
        """A propulsion command (commanded shaft speeds, rpm) in force from t_s on."""
        try:
            self._validate_command((port_rpm_cmd, stbd_rpm_cmd))
            if not math.isfinite(t_s) or (self._t_last is not None and t_s > self._t_last + MAX_COMMAND_LEAD_S):
                raise FixRejected("command_time_ahead", f"command at {t_s} is past the newest fix {self._t_last} + {MAX_COMMAND_LEAD_S} s")
        except FixRejected as rejected:
            self.rejections[rejected.reason] += 1
            raise
        self._set_command(t_s, (port_rpm_cmd, stbd_rpm_cmd))

    def feed(
        self,
        t_s: float,
        lat_deg: float,
        lon_deg: float,
        sog_mps: float,
        cog_deg: float,
        inputs: tuple[float, ...] | None = None,
        commands: tuple[float, float] | None = None,
    ) -> Estimate:
        """Add a fix (receiver time, WGS-84 position, speed and course over ground).
        ``inputs`` overrides the kinematic model's GNSS-derived (a, r); ``commands`` is the
        propulsion command (port, stbd rpm) in force from this fix on."""
        pending = self.prepare(t_s, lat_deg, lon_deg, sog_mps, cog_deg, inputs, commands)
        if pending.needs_step:
            result = self.bank.step([self._slot], pending.y[None, :], pending.u[None, :], np.array([pending.dt_s]))
            return self.finish(pending, result.excited[0], bool(result.frozen[0]), bool(result.reset[0]))
        return self.finish(pending)

    def prepare(self, t_s, lat_deg, lon_deg, sog_mps, cog_deg, inputs=None, commands=None) -> "PendingFix":
        """Validate a fix and turn it into the filter's y, u and dt; raises FixRejected. The
        caller steps the bank (alone, or with other vessels' fixes: ``Fleet``), then calls
        ``finish``."""
        try:
            self._validate(t_s, lat_deg, lon_deg, sog_mps, cog_deg, inputs)
            if commands is not None:
                self._validate_command(commands)
            elif isinstance(self.model, OtterModel) and self._n_cmd is None:
                raise FixRejected("no_command", "the otter model needs a propulsion command first")
        except FixRejected as rejected:
            self.rejections[rejected.reason] += 1
            raise
        if self._origin is None:
            self._origin = NedOrigin(lat_deg, lon_deg, flat_earth=self.config.flat_earth)
        north, east = self._origin.to_ne(lat_deg, lon_deg)
        derived = self._inputs.update(t_s, sog_mps, math.radians(cog_deg))
        u = self._step_inputs(t_s, derived, inputs)
        if commands is not None:
            self._set_command(t_s, commands)
        y = np.array([float(north), float(east), sog_mps, derived.course_rad])
        started = self._slot is None or derived.restarted
        if self._slot is None:
            self._slot = self.bank.add(y, theta0=self.theta0, hull=self._hull_row())
        elif derived.restarted:
            self.bank.restart_state(self._slot, y)
        if started:
            self._fixes_since_start, self._t_start = 1, t_s
        else:
            self._fixes_since_start += 1
        dt = t_s - self._t_last if self._t_last is not None else 0.0
        self._t_last = t_s
        return PendingFix(self, t_s, y, u, dt, derived.low_speed, needs_step=not started)

    @property
    def slot(self) -> int | None:
        return self._slot

    def release(self) -> None:
        """Give the vessel's slot back to a shared bank (the vessel moved to another worker)."""
        if self._slot is not None:
            self.bank.remove(self._slot)
            self._slot = None

    def finish(self, pending: "PendingFix", excited=None, frozen: bool = False, reset: bool = False) -> Estimate:
        """The estimate after the bank has stepped this fix (or without a step, on a start)."""
        status: Status = "warming_up"
        if excited is None:
            excited = np.zeros(self.bank.p, dtype=bool)
        elif reset:
            self.resets += 1
            self._fixes_since_start, self._t_start = 1, pending.t_s
            status = "reset"
        elif self._fixes_since_start >= self.config.warmup_fixes and pending.t_s - self._t_start >= self.config.warmup_s:
            status = "no_excitation" if frozen or pending.low_speed else "ok"
        return self._estimate(pending.t_s, status, excited, pending.u, pending.low_speed)

    def _hull_row(self):
        return self.model.params_row(self.config.hull) if isinstance(self.model, OtterModel) else None

    def _step_inputs(self, t_s: float, derived, inputs) -> np.ndarray:
        """u for the step that ends at this fix."""
        if isinstance(self.model, OtterModel):
            self._advance_shafts(t_s)
            hull = self.config.hull
            if self._thrust_time_s > 0.0:
                u = self._thrust_sum / self._thrust_time_s
            else:
                u = thrust_n(self._shaft_radps, hull.k_fwd, hull.k_rev)
            self._thrust_sum, self._thrust_time_s = np.zeros(2), 0.0
            return u
        if inputs is None:
            return np.array([derived.a_mps2, derived.r_radps])
        cfg = self.config.inputs  # supplied inputs are saturated like derived ones (eqs 7-8)
        return saturate(np.asarray(inputs, dtype=float), np.array([cfg.a_max_mps2, cfg.r_max_radps]))

    def _set_command(self, t_s: float, rpm) -> None:
        hull = self.config.hull
        n_cmd = np.clip(np.asarray(rpm, dtype=float) / RPM_PER_RADPS, -hull.n_max_radps, hull.n_max_radps)
        if self._n_cmd is None:  # the first command we hear of: take the shafts as settled on it
            self._shaft_radps, self._t_shaft = n_cmd, t_s
        self._advance_shafts(t_s)
        self._n_cmd = n_cmd

    def _advance_shafts(self, t_s: float) -> None:
        """Run the shaft lag under the command in force up to t_s, integrating the thrust.
        A message older than the shafts' clock (commands and fixes travel apart) moves nothing."""
        if self._n_cmd is None or t_s <= self._t_shaft:
            return
        hull, dt = self.config.hull, t_s - self._t_shaft
        n_mean, self._shaft_radps = shaft_lag_mean(self._shaft_radps, self._n_cmd, dt, hull.shaft_tau_s)
        self._thrust_sum += dt * thrust_n(n_mean, hull.k_fwd, hull.k_rev)
        self._thrust_time_s += dt
        self._t_shaft = t_s

    def _validate(self, t_s, lat_deg, lon_deg, sog_mps, cog_deg, inputs) -> None:
        values = (t_s, lat_deg, lon_deg, sog_mps, cog_deg)
        if not _all_finite(values):
            raise FixRejected("non_finite", f"fix values must be finite numbers, got {values}")
        if abs(lat_deg) >= 90.0:  # no tangent frame at a pole (and no Otter sails there)
            raise FixRejected("lat_out_of_range", f"|lat| >= 90: {lat_deg}")
        if abs(lon_deg) > 180.0:
            raise FixRejected("lon_out_of_range", f"|lon| > 180: {lon_deg}")
        if not 0.0 <= sog_mps <= MAX_SOG_MPS:
            raise FixRejected("sog_out_of_range", f"SOG must be in [0, {MAX_SOG_MPS}] m/s: {sog_mps}")
        if not 0.0 <= cog_deg <= 360.0:
            raise FixRejected("cog_out_of_range", f"COG must be in [0, 360] deg: {cog_deg}")
        if inputs is not None:
            if len(inputs) != len(self.model.input_names) or not _all_finite(inputs):
                raise FixRejected("bad_inputs", f"need finite {self.model.input_names}, got {inputs}")
        if self._t_last is not None:
            if 0.0 <= t_s - self._t_last < MIN_FIX_GAP_S:
                raise FixRejected("repeated_timestamp", f"t_s {t_s} repeats the last fix {self._t_last}")
            if t_s < self._t_last:
                self._behind += 1
                if self._behind < CLOCK_RESTART_AFTER:
                    raise FixRejected("out_of_order", f"t_s {t_s} is older than the last fix {self._t_last}")
                # one bogus future fix (or a receiver clock reset) must not lock the vessel out
                self.rejections["clock_restart"] += 1
                self._restart_clock(t_s)
        self._behind = 0

    def _restart_clock(self, t_s: float) -> None:
        """Take t_s as the vessel's time from now on: inputs and shafts start over (the filter
        restarts its state on this fix; what it learned of the faults stays)."""
        self._inputs = GnssInputEstimator(self.config.inputs)
        self._t_last, self._behind = None, 0
        self._t_shaft, self._thrust_sum, self._thrust_time_s = t_s, np.zeros(2), 0.0

    def _validate_command(self, rpm) -> None:
        if len(rpm) != 2 or not _all_finite(rpm):
            raise FixRejected("bad_command", f"need finite (port_rpm_cmd, stbd_rpm_cmd), got {rpm}")
        if max(abs(v) for v in rpm) > MAX_RPM:
            raise FixRejected("command_out_of_range", f"|rpm| > {MAX_RPM}: {rpm}")

    def side_excitation(self) -> dict[str, float]:
        """Smoothed excitation per propeller: theta's own for the otter model; for the kinematic
        model both sides rest on both directions, so the weaker one."""
        if self._slot is None:
            return {side: 0.0 for side in SIDES}
        level = self.bank.excitation[self._slot]
        per_side = level if isinstance(self.model, OtterModel) else np.full(2, level.min())
        return dict(zip(SIDES, per_side.tolist()))

    def _side_losses(self, u: np.ndarray, std: np.ndarray):
        """(loss, loss_std, side_excited) per propeller, each a pair (port, stbd), from theta
        and its 1-sigma ``std``."""
        bank, slot = self.bank, self._slot
        theta = bank.theta[slot]
        enough = bank.excitation[slot] >= self.config.tuning.excitation_min
        if isinstance(self.model, OtterModel):
            return theta, std, enough
        speed = bank.x[slot, 2]

        def losses(th):
            return kinematic_side_losses(th[0], th[1], u[0], u[1], speed, self.config.hull)

        port, stbd, port_seen, stbd_seen = losses(theta)
        spread = [np.subtract(losses(theta + np.eye(2)[j] * std[j])[:2], (port, stbd)) for j in range(2)]
        loss_std = np.sqrt(spread[0] ** 2 + spread[1] ** 2)  # first-order propagation of theta's 1-sigma
        return np.array([port, stbd]), loss_std, np.array([port_seen, stbd_seen]) & enough.all()

    def _estimate(self, t_s, status, excited, u, low_speed) -> Estimate:
        bank, slot, m = self.bank, self._slot, self.model
        names = m.theta_names
        std = bank.theta_std(slot)[0]
        loss, loss_std, side_excited = self._side_losses(u, std)
        return Estimate(
            t_s=t_s,
            model=m.name,
            status=status,
            state=dict(zip(m.state_names, bank.x[slot].tolist())),
            theta=dict(zip(names, bank.theta[slot].tolist())),
            theta_std=dict(zip(names, std.tolist())),
            excitation=dict(zip(names, bank.excitation[slot].tolist())),
            excited=dict(zip(names, (bool(e) for e in excited))),
            inputs=dict(zip(m.input_names, u.tolist())),
            low_speed=low_speed,
            loss=dict(zip(SIDES, np.asarray(loss, dtype=float).tolist())),
            loss_std=dict(zip(SIDES, np.asarray(loss_std, dtype=float).tolist())),
            side_excited=dict(zip(SIDES, (bool(e) and status == "ok" for e in side_excited))),
            side_excitation=self.side_excitation(),
        )
