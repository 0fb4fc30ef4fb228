"""A whole log through one twin, offline: per-propeller estimates over time, a summary and
every alert, with the aggregator's rule (``propwatch analyze``).

Fixes are any objects with t_s, lat_deg, lon_deg, sog_mps, cog_deg and optional
port_rpm_cmd, stbd_rpm_cmd. With ``learn_s`` the first seconds of the log itself are declared
healthy: the hull is learned from them and frozen, and nothing is judged before they end.
"""

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from schemas.messages import Alert, FaultEstimate, GnssFix
from services.alerting.rule import AlertTracker, default_rules, judge_estimate
from services.twin.calibration import Calibration, calibrate
from services.twin.estimate_message import fault_estimate
from services.twin.otter_params import OtterParams
from services.twin.thrust import SIDES
from services.twin.twin import FixRejected, Twin, TwinConfig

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
TRACE_COLUMNS = (*ESTIMATE_COLUMNS, "speed_mps", "course_rad", *FIX_COLUMNS)


@dataclass(frozen=True, slots=True)
class TracePoint:
    """One used fix and the estimate it gave, as the live fleet would have published them."""

    fix: GnssFix
    estimate: FaultEstimate

    def row(self) -> dict:
        est, fix = self.estimate, self.fix
        return {
            **{c: getattr(est, c) for c in ESTIMATE_COLUMNS},
            "speed_mps": est.state["speed_mps"],
            "course_rad": est.state["course_rad"],
            **{c: getattr(fix, c) for c in FIX_COLUMNS},
        }


@dataclass
class AnalysisResult:
    model: str
    duration_s: float
    fixes_used: int
    rejected: Counter
    trace: list[TracePoint] = field(default_factory=list)
    transitions: list[Alert] = field(default_factory=list)  # every alert transition, in order
    sides: dict = field(default_factory=dict)
    calibration: Calibration | None = None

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


def has_commands(fixes) -> bool:
    return bool(fixes) and all(f.port_rpm_cmd is not None and f.stbd_rpm_cmd is not None for f in fixes)


def choose_model(fixes, model: str) -> str:
    if model == "auto":
        return "otter" if has_commands(fixes) else "kinematic"
    if model == "otter" and not has_commands(fixes):
        raise ValueError("the otter model needs port_rpm_cmd and stbd_rpm_cmd on every fix")
    return model


def analyze(
    fixes,
    model: str = "auto",
    hull: OtterParams = OtterParams(),
    learn_s: float = 0.0,
    rules=None,
    vessel: str = "vessel",
) -> AnalysisResult:
    fixes = list(fixes)
    if not fixes:
        raise ValueError("no fixes to analyze")
    model = choose_model(fixes, model)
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
    twin = Twin(TwinConfig(model=model, hull=hull))
    trackers = [AlertTracker(rule) for rule in (rules or default_rules())]
    result = AnalysisResult(model, round(float(fixes[-1].t_s - t0), 3), 0, twin.rejections, calibration=calibration)
    for fix in fixes:
        commands = (fix.port_rpm_cmd, fix.stbd_rpm_cmd) if model == "otter" else None
        try:
            measured = (
                getattr(fix, "port_rpm_meas", None),
                getattr(fix, "stbd_rpm_meas", None),
            )  # where the log has them
            if commands and measured != (None, None):  # measured shaft speeds: the shafts' state
                twin.command(fix.t_s, *commands, *measured)
            est = twin.feed(fix.t_s, fix.lat_deg, fix.lon_deg, fix.sog_mps, fix.cog_deg, commands=commands)
        except FixRejected:
            continue  # counted in twin.rejections
        result.fixes_used += 1
        estimate = fault_estimate(
            vessel,
            est.t_s,
            est.model,
            est.status,
            *([d[side] for side in SIDES] for d in (est.loss, est.loss_std, est.side_excited, est.side_excitation)),
            judged=est.t_s >= t0 + learn_s,
            state=est.state,
        )
        gnss = GnssFix(t_s=fix.t_s, lat_deg=fix.lat_deg, lon_deg=fix.lon_deg, sog_mps=fix.sog_mps, cog_deg=fix.cog_deg)
        result.trace.append(TracePoint(gnss, estimate))
        result.transitions += judge_estimate(trackers, estimate)
    if not result.fixes_used:
        raise ValueError(f"no usable fix: rejected {dict(twin.rejections)}")
    result.sides = _summarise(result.trace, twin)
    return result


def _summarise(trace: list[TracePoint], twin: Twin) -> dict:
    """Per side, of the judged estimates (those the alert rule takes): the median loss over the
    last 30 s, the largest, and the share of estimates judged (None where nothing was); and,
    apart, the largest raw estimate, unjudged ones included (what the filter said while it
    could not tell), and the last excitation."""
    sides = {}
    t_end = trace[-1].estimate.t_s
    for side in SIDES:
        judged = [p.estimate for p in trace if getattr(p.estimate, f"{side}_excited")]
        final = [getattr(e, f"{side}_loss") for e in judged if e.t_s >= t_end - FINAL_WINDOW_S]
        sides[side] = {
            "loss_final": float(np.median(final)) if final else None,
            "loss_max": max((getattr(e, f"{side}_loss") for e in judged), default=None),
            "judged_share": len(judged) / len(trace),
            "raw_loss_max": max(getattr(p.estimate, f"{side}_loss") for p in trace),
            "excitation_final": twin.side_excitation()[side],
        }
    return sides
