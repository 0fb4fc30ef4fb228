"""Whole logs through the twin, offline: per-propeller estimates over time, a summary and
every alert, with the aggregator's rule (``propwatch analyze``).

``analyze_many`` runs many logs as one batched fleet (``services.analysis.batch``: one
``TwinGroup`` per model, each log a slot with its own hull, the logs whole); ``analyze``
is a fleet of one, so a log gives the same report alone or in a batch.

Fixes are any objects with t_s, lat_deg, lon_deg, sog_mps, cog_deg and optional
port_rpm_cmd, stbd_rpm_cmd (and port_rpm_meas, stbd_rpm_meas). With ``learn_s`` the first
seconds of each log itself are declared healthy: its hull is learned from them and frozen, and
nothing is judged before they end.
"""

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from schemas.messages import Alert, FaultEstimate, GnssFix
from services.analysis.batch import LogColumns, LogRun, estimate_of, run_logs
from services.twin.calibration import Calibration, calibrate
from services.twin.current import CurrentConfig
from services.twin.otter_params import OtterParams
from services.twin.thrust import SIDES
from services.twin.twin import TwinConfig

FINAL_WINDOW_S = 30.0

# the trace CSV: the estimate's fields, the model's speed and course, the fix
ESTIMATE_COLUMNS = (
    "t_s",
    "status",
    "port_loss",
    "stbd_loss",
    "port_loss_std",
    "stbd_loss_std",
    "common_loss",
    "port_one_sided",
    "stbd_one_sided",
    "port_excited",
    "stbd_excited",
    "port_excitation",
    "stbd_excitation",
)
FIX_COLUMNS = ("lat_deg", "lon_deg", "sog_mps", "cog_deg")
# the filter's speed and course (through the water), and the current it judged in
STATE_COLUMNS = ("speed_mps", "course_rad", "current_north_mps", "current_east_mps")
TRACE_COLUMNS = (*ESTIMATE_COLUMNS, *STATE_COLUMNS, *FIX_COLUMNS)


@dataclass(frozen=True, slots=True)
class TracePoint:
    """One used fix and the estimate it gave, as the live fleet would have published them."""

    fix: GnssFix
    estimate: FaultEstimate

    def row(self) -> dict:
        est, fix = self.estimate, self.fix
        return {
            **{c: getattr(est, c) for c in ESTIMATE_COLUMNS},
            **{c: est.state[c] for c in STATE_COLUMNS},
            **{c: getattr(fix, c) for c in FIX_COLUMNS},
        }


@dataclass
class AnalysisResult:
    model: str
    duration_s: float
    fixes_used: int
    rejected: Counter
    transitions: list[Alert] = field(default_factory=list)  # every alert transition, in order
    sides: dict = field(default_factory=dict)
    calibration: Calibration | None = None
    t_first_s: float = 0.0  # the first used fix's time
    run: LogRun | None = None  # the estimates' columns
    fixes: LogColumns | None = None  # the log's
    _trace: list | None = field(default=None, repr=False)

    @property
    def trace(self) -> list[TracePoint]:
        """Every used fix and its estimate as messages, built on first use (the trace CSV and
        the recording need them; the report does not)."""
        if self._trace is None:
            run, cols, names = self.run, self.fixes, None
            self._trace = []
            for j, k in enumerate(run.k.tolist()):
                names = names or _state_names(self.model)
                estimate = estimate_of(run, j, self.model, state=dict(zip(names, run.x[j].tolist())))
                fix = GnssFix(
                    t_s=float(cols.t_s[k]),
                    lat_deg=float(cols.lat_deg[k]),
                    lon_deg=float(cols.lon_deg[k]),
                    sog_mps=float(cols.sog_mps[k]),
                    cog_deg=float(cols.cog_deg[k]),
                )
                self._trace.append(TracePoint(fix, estimate))
        return self._trace

    @property
    def alerts(self) -> list[dict]:
        """Each time an alert fired: when, its value and threshold, and when it cleared (None
        if it never did)."""
        fired, open_ = [], {}
        for a in self.transitions:
            if a.state == "firing":
                fired.append(
                    {
                        "t_s": a.t_s,
                        "kind": a.kind,
                        "side": a.side,
                        "level": a.level,
                        "value": a.value,
                        "threshold": a.threshold,
                        "cleared_s": None,
                    }
                )
                open_[a.alert_id] = fired[-1]
            elif a.state == "resolved" and a.alert_id in open_:
                open_.pop(a.alert_id)["cleared_s"] = a.t_s
        return fired

    def to_json(self, vessel: str) -> dict:
        return {
            "vessel": vessel,
            "model": self.model,
            "duration_s": self.duration_s,
            "sides": self.sides,
            "alerts": self.alerts,
        }


def _state_names(model: str) -> tuple:
    from services.twin.models import MODELS
    from services.twin.twin import CURRENT_NAMES

    return (*MODELS[model]().state_names, *CURRENT_NAMES)


def choose_model(cols: LogColumns, model: str) -> str:
    """The model for a log's columns (read with their commands): the otter model needs one on every fix."""
    commanded = len(cols) > 0 and bool(np.isfinite(cols.rpm).all())
    if model == "auto":
        return "otter" if commanded else "kinematic"
    if model == "otter" and not commanded:
        raise ValueError("the otter model needs port_rpm_cmd and stbd_rpm_cmd on every fix")
    return model


def analyze(
    fixes,
    model: str = "auto",
    hull: OtterParams = OtterParams(),
    learn_s: float = 0.0,
    rules=None,
    vessel: str = "vessel",
    progress=None,
    current: CurrentConfig = CurrentConfig(),
) -> AnalysisResult:
    """One log: a fleet of one (``analyze_many``); raises ValueError when it cannot be analyzed."""
    (result,) = analyze_many([(vessel, fixes)], model, hull, learn_s, rules, progress, current)
    if isinstance(result, ValueError):
        raise result
    return result


def analyze_many(
    logs,
    model: str = "auto",
    hull: OtterParams = OtterParams(),
    learn_s: float = 0.0,
    rules=None,
    progress=None,
    current: CurrentConfig = CurrentConfig(),
) -> list:
    """Logs, (vessel, fixes) each, as one batched fleet: one TwinGroup per model (``model``:
    auto, kinematic or otter, for every log), each log with ``hull`` or, with ``learn_s``, the
    hull learned from its own first seconds, judged in the water's current found from the
    turns where ``current`` is enabled (docs/design.md 3.1b). Per log, in order, its
    AnalysisResult, or the ValueError that says why it could not be analyzed (no fix, no
    commands for the otter model or for learning, no usable fix). ``progress(n)`` is told each group call's fixes."""
    out: list = [None] * len(logs)
    prepared = {}  # model -> [(index, vessel, columns, hull, t0, calibration)]
    for i, (vessel, fixes) in enumerate(logs):
        try:
            prepared_log = _prepare(list(fixes), model, hull, learn_s)
        except ValueError as error:
            out[i] = error
            continue
        prepared.setdefault(prepared_log[0], []).append((i, vessel, *prepared_log[1:]))
    for name, members in prepared.items():
        runs = run_logs(
            TwinConfig(model=name, current=current),
            [m[2] for m in members],
            [m[3] for m in members],
            [m[1] for m in members],
            judged_from_s=[m[4] + learn_s for m in members],
            rules=rules,
            progress=progress,
        )
        for (i, _, cols, _, t0, calibration), run in zip(members, runs):
            out[i] = _result(name, cols, t0, calibration, run)
    return out


def _prepare(fixes, model: str, hull: OtterParams, learn_s: float):
    """(model, columns, hull, t0, calibration) of one log, or ValueError."""
    if not fixes:
        raise ValueError("no fixes to analyze")
    cols = LogColumns.from_fixes(fixes, commands=True)
    model = choose_model(cols, model)
    if model != "otter":
        cols.rpm = cols.rpm_meas = None
    t0 = fixes[0].t_s
    calibration = None
    if learn_s > 0.0:
        if model != "otter":
            raise ValueError("--learn needs the otter model (propulsion commands): GNSS alone cannot learn a hull")
        learning = [f for f in fixes if f.t_s < t0 + learn_s]
        calibration = calibrate(
            [(f.t_s, f.lat_deg, f.lon_deg, f.sog_mps, f.cog_deg, f.port_rpm_cmd, f.stbd_rpm_cmd) for f in learning],
            hull,
        )
        hull = calibration.params
    return model, cols, hull, t0, calibration


def _result(model: str, cols: LogColumns, t0: float, calibration, run: LogRun):
    if not len(run.k):
        return ValueError(f"no usable fix: rejected {dict(run.rejected)}")
    return AnalysisResult(
        model,
        round(float(cols.t_s[-1] - t0), 3),
        len(run.k),
        run.rejected,
        transitions=run.transitions,
        sides=_summarise(run),
        calibration=calibration,
        t_first_s=float(run.t_s[0]),
        run=run,
        fixes=cols,
    )


def _summarise(run: LogRun) -> dict:
    """Per side, of the judged estimates (those the alert rule takes): the median loss over the
    last 30 s, the largest, and the share of estimates judged (None where nothing was); and,
    apart, the largest raw estimate, unjudged ones included (what the filter said while it
    could not tell), and the last excitation."""
    sides = {}
    t_end = run.t_s[-1]
    final_window = run.t_s >= t_end - FINAL_WINDOW_S
    for s, side in enumerate(SIDES):
        judged = run.side_excited[:, s]
        loss = run.loss[:, s]
        final = loss[judged & final_window]
        sides[side] = {
            "loss_final": float(np.median(final)) if len(final) else None,
            "loss_max": float(loss[judged].max()) if judged.any() else None,
            "judged_share": int(judged.sum()) / len(loss),
            "raw_loss_max": float(loss.max()),
            "excitation_final": run.excitation_final[side],
        }
    return sides
