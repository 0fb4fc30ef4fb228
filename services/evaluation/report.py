"""The campaign's report: per run outcomes, per cell and per loss size figures, and the targets
each against its measured figure (a plain dict, JSON-ready; ``format_table`` for people)."""

import math
from collections import defaultdict

from services.alerting.rule import default_rules
from services.evaluation import metrics
from services.evaluation.campaign import Campaign
from services.evaluation.runner import Commissioned, RunRecord

HEALTHY_HOURS_REQUIRED = 10.0
DETECT_WITHIN_S = 30.0
ESTIMATE_WITHIN = 0.05
DEAD_WITHIN_S = 10.0
FOR_S = default_rules()[0].for_s


def _r(value, digits=4):
    return None if value is None or (isinstance(value, float) and not math.isfinite(value)) else round(value, digits)


def run_outcome(record: RunRecord, window_s: float) -> dict:
    spec, fault = record.spec, record.spec.fault
    det = metrics.detection(fault, record.transitions)
    (pm, ps), (sm, ss) = metrics.final_error(record.t_rel, record.loss, record.loss_true, spec.duration_s, window_s)
    inside = record.t_rel >= spec.duration_s - window_s
    est = record.loss[inside].mean(axis=0).tolist() if inside.any() else [math.nan, math.nan]
    true = record.loss_true[inside].mean(axis=0).tolist() if inside.any() else [math.nan, math.nan]
    out = {
        "run": spec.name,
        "vessel": spec.vessel,
        "cell": spec.cell.name,
        "sea": spec.cell.sea,
        "manoeuvre": spec.cell.manoeuvre,
        "speed": spec.cell.speed,
        "receiver": spec.cell.receiver,
        "fault": fault.label,
        "fault_kind": fault.kind,
        "side": fault.side,
        "loss": fault.loss,
        "duration_s": spec.duration_s,
        "fixes": record.fixes,
        "rejected": record.rejected,
        "false_alarms": metrics.false_alarms(fault, record.transitions),
        "expected_alert": det.expected,
        "pending_delay_s": _r(det.pending_delay_s, 3),
        "firing_delay_s": _r(det.firing_delay_s, 3),
        "missed": det.missed,
        "final_estimate": {"port": _r(est[0]), "stbd": _r(est[1])},
        "final_true": {"port": _r(true[0]), "stbd": _r(true[1])},
        "final_error": {
            "port": {"mean": _r(pm), "std": _r(ps)},
            "stbd": {"mean": _r(sm), "std": _r(ss)},
        },
        "alerts_fired": sum(1 for t in record.transitions if t[4] == "firing"),
    }
    if fault.kind == "dead":
        out["warning_pending_delay_s"] = _r(det.warning_pending_delay_s, 3)
        out["warning_firing_delay_s"] = _r(det.warning_firing_delay_s, 3)
    if fault.side in ("port", "stbd"):
        out["faulty_side_alerted"] = metrics.alerted_side(fault, record.transitions)
        out["other_side_silent"] = metrics.other_side_silent(fault, record.transitions)
    if fault.kind in ("foul-one", "foul-both"):
        out["first_kind_fired"] = metrics.first_kind_fired(fault, record.transitions)
    return out


def _faulty_sides(o: dict) -> list[str]:
    if o["fault_kind"] == "healthy":
        return []
    return ["port", "stbd"] if o["side"] == "both" else [o["side"]]


def _healthy_sides(o: dict) -> list[str]:
    return [s for s in ("port", "stbd") if s not in _faulty_sides(o)]


def _false_rates(outcomes: list[dict]) -> dict:
    hours = sum(o["duration_s"] for o in outcomes) / 3600.0
    counts = {k: sum(o["false_alarms"][k] for o in outcomes) for k in metrics.KINDS}
    return {
        "vessel_hours": round(hours, 4),
        "false_alarms": counts,
        "false_alarms_per_vessel_hour": {k: _r(c / hours if hours else None) for k, c in counts.items()},
    }


def _group(outcomes: list[dict]) -> dict:
    """Figures of a set of runs of one loss size."""
    expected = [o for o in outcomes if o["expected_alert"]]
    missed = sum(o["missed"] for o in expected)
    out = {
        "runs": len(outcomes),
        **_false_rates(outcomes),
        "pending_delay_s": metrics.quantiles(
            [o["pending_delay_s"] for o in expected if o["pending_delay_s"] is not None],
            sum(o["pending_delay_s"] is None for o in expected),
        ),
        "firing_delay_s": metrics.quantiles([o["firing_delay_s"] for o in expected if not o["missed"]], missed),
        "missed": missed if expected else None,
        "estimate_error": metrics.mean_std(o["final_error"][s]["mean"] for o in outcomes for s in _faulty_sides(o)),
        "estimate_std_in_run": metrics.mean_std(o["final_error"][s]["std"] for o in outcomes for s in _faulty_sides(o)),
        "healthy_side_error": metrics.mean_std(
            o["final_error"][s]["mean"] for o in outcomes for s in _healthy_sides(o)
        ),
    }
    if any("faulty_side_alerted" in o for o in outcomes):
        out["faulty_side_alerted"] = sum(o.get("faulty_side_alerted", False) for o in outcomes)
        out["other_side_alerted"] = sum(not o.get("other_side_silent", True) for o in outcomes)
    firsts = [o["first_kind_fired"] for o in outcomes if "first_kind_fired" in o]
    if firsts:
        counts = defaultdict(int)
        for f in firsts:
            counts[f or "none"] += 1
        out["first_kind_fired"] = dict(sorted(counts.items()))
    return out


def _target(name, description, figure, target, unit, met, margin, note="", **extra) -> dict:
    return {
        "name": name,
        "description": description,
        "figure": figure,
        "target": target,
        "unit": unit,
        "met": bool(met),
        "margin": margin,
        "note": note,
        **extra,
    }


def targets(outcomes: list[dict]) -> list[dict]:
    out = []

    # 1. no false propeller_loss in >= 10 healthy vessel-hours, moderate sea, survey + S, both speeds
    healthy = [
        o
        for o in outcomes
        if o["fault_kind"] == "healthy" and o["sea"] == "moderate" and o["manoeuvre"] in ("survey", "s-turn")
    ]
    hours = sum(o["duration_s"] for o in healthy) / 3600.0
    count = sum(o["false_alarms"]["propeller_loss"] for o in healthy)
    speeds = sorted({o["speed"] for o in healthy})
    manoeuvres = sorted({o["manoeuvre"] for o in healthy})
    covered = hours >= HEALTHY_HOURS_REQUIRED and len(speeds) == 2 and len(manoeuvres) == 2
    out.append(
        _target(
            "healthy_no_false_propeller_loss",
            "no false propeller_loss alert in >= 10 healthy vessel-hours, moderate sea, survey and S, cruise and slow",
            count,
            0,
            "alerts",
            count == 0 and covered,
            -count,
            ""
            if covered
            else f"only {hours:.2f} of {HEALTHY_HOURS_REQUIRED:g} vessel-hours ({', '.join(manoeuvres)};"
            f" {', '.join(speeds)}): run --size full",
            vessel_hours=round(hours, 4),
            per_vessel_hour=_r(count / hours if hours else None),
            efficiency_false_alarms=sum(o["false_alarms"]["propulsion_efficiency"] for o in healthy),
        )
    )

    # 2. one-sided >= 20 % firing within 30 s median in every manoeuvre x sea <= moderate x speed
    big = [
        o
        for o in outcomes
        if o["fault_kind"] == "step" and o["loss"] >= 0.20 - 1e-9 and o["sea"] in ("calm", "moderate")
    ]
    groups = defaultdict(list)
    for o in big:
        groups[(o["manoeuvre"], o["sea"], o["speed"])].append(o)
    per_group = {}
    worst = None
    for key, runs in sorted(groups.items()):
        q = metrics.quantiles([o["firing_delay_s"] for o in runs if not o["missed"]], sum(o["missed"] for o in runs))
        median = math.inf if q["median"] is None else q["median"]
        per_group["/".join(key)] = {
            "median_s": q["median"],
            "runs": len(runs),
            "missed": sum(o["missed"] for o in runs),
        }
        worst = median if worst is None else max(worst, median)
    loud = sum(not o["other_side_silent"] for o in big)
    n_groups = len(groups)
    full_cover = n_groups == 3 * 2 * 2
    out.append(
        _target(
            "one_sided_20pct_detected_30s",
            "one-sided loss >= 20 % firing within 30 s of onset (median) in every manoeuvre and sea up to moderate,"
            " both speeds, other side silent",
            None if worst is None or math.isinf(worst) else worst,
            DETECT_WITHIN_S,
            "s (worst group median)",
            worst is not None and worst <= DETECT_WITHIN_S and loud == 0 and full_cover,
            None if worst is None or math.isinf(worst) else round(DETECT_WITHIN_S - worst, 3),
            ("" if full_cover else f"covers {n_groups} of 12 manoeuvre/sea/speed groups: run --size full")
            + ("" if worst is None or not math.isinf(worst) else " a group's median run was missed"),
            other_side_alerted=loud,
            runs=len(big),
            groups=per_group,
        )
    )

    # 3. 10-12 % estimated within +-0.05 and not alerted
    mid = [o for o in outcomes if o["fault_kind"] == "step" and 0.10 - 1e-9 <= o["loss"] <= 0.12 + 1e-9]
    errors = [o["final_error"][o["side"]]["mean"] for o in mid if o["final_error"][o["side"]]["mean"] is not None]
    worst_err = max((abs(e) for e in errors), default=None)
    alerted = sum(o["faulty_side_alerted"] or not o["other_side_silent"] for o in mid)
    out.append(
        _target(
            "loss_10_12pct_estimated_not_alerted",
            "a one-sided loss of 10-12 % estimated within +-0.05 (every run, last 60 s) and not alerted",
            _r(worst_err),
            ESTIMATE_WITHIN,
            "|estimate - truth| (worst run)",
            worst_err is not None and worst_err <= ESTIMATE_WITHIN and alerted == 0,
            None if worst_err is None else round(ESTIMATE_WITHIN - worst_err, 4),
            "",
            runs=len(mid),
            alerted_runs=alerted,
            within=sum(abs(e) <= ESTIMATE_WITHIN for e in errors),
            error=metrics.mean_std(errors),
        )
    )

    # 4. dead propeller critical within 10 s: pending-critical judged; firing reported
    dead = [o for o in outcomes if o["fault_kind"] == "dead"]
    pend = metrics.quantiles(
        [o["pending_delay_s"] for o in dead if o["pending_delay_s"] is not None],
        sum(o["pending_delay_s"] is None for o in dead),
    )
    fire = metrics.quantiles([o["firing_delay_s"] for o in dead if not o["missed"]], sum(o["missed"] for o in dead))
    out.append(
        _target(
            "dead_propeller_critical_10s",
            "a dead propeller critical within 10 s of onset: judged on the first pending critical (median)",
            pend["median"],
            DEAD_WITHIN_S,
            "s (median pending-critical delay)",
            pend["median"] is not None and pend["median"] <= DEAD_WITHIN_S,
            None if pend["median"] is None else round(DEAD_WITHIN_S - pend["median"], 3),
            f"the rule's for_s of {FOR_S:g} s makes firing within 10 s of onset impossible by construction:"
            " the pending-critical delay is judged, the firing delay reported",
            runs=len(dead),
            pending_delay_s=pend,
            firing_delay_s=fire,
            missed=sum(o["missed"] for o in dead),
        )
    )

    # 5. fouling of both sides: propulsion_efficiency, never propeller_loss
    both = [o for o in outcomes if o["fault_kind"] == "foul-both"]
    raised = sum(not o["missed"] for o in both)
    wrong = sum(o["false_alarms"]["propeller_loss"] for o in both)
    wrong_runs = sum(o["false_alarms"]["propeller_loss"] > 0 for o in both)
    out.append(
        _target(
            "fouling_both_efficiency_not_propeller",
            "gradual fouling of both sides raises propulsion_efficiency, never propeller_loss",
            wrong,
            0,
            "propeller_loss alerts",
            bool(both) and raised == len(both) and wrong == 0,
            -wrong,
            "",
            runs=len(both),
            efficiency_raised=raised,
            runs_with_propeller_loss=wrong_runs,
        )
    )
    return out


def build_report(campaign: Campaign, commissioned: list[Commissioned], records: list[RunRecord]) -> dict:
    outcomes = [run_outcome(r, campaign.final_window_s) for r in records]
    by_loss, by_cell = defaultdict(list), defaultdict(list)
    for o in outcomes:
        by_loss[o["fault"]].append(o)
        by_cell[o["cell"]].append(o)
    loss_keys = sorted(by_loss, key=_loss_order)
    speeds = [c.speed_min_mps for c in commissioned] + [c.speed_max_mps for c in commissioned]  # SOG p2-p98
    return {
        "campaign": {
            "size": campaign.size,
            "seed": campaign.seed,
            "vessels": len(campaign.vessels),
            "runs": len(campaign.runs),
            "vessel_hours": round(campaign.vessel_hours, 4),
            "healthy_vessel_hours": round(
                sum(o["duration_s"] for o in outcomes if o["fault_kind"] == "healthy") / 3600.0, 4
            ),
            "onset_s": campaign.onset_s,
            "final_window_s": campaign.final_window_s,
            "commissioning": {
                "vessel_hours": round(campaign.commissioning_hours, 4),
                "duration_s": campaign.vessels[0].commissioning_s,
                "sea": campaign.vessels[0].commissioning_sea,
                "manoeuvre": "survey (lawnmower)",
                "leg_speeds_mps": list(campaign.commissioning_speeds_mps),
                "sog_range_mps": [round(min(speeds), 3), round(max(speeds), 3)],
            },
        },
        "targets": targets(outcomes),
        "overall": {**_false_rates(outcomes), "runs": len(outcomes)},
        "healthy_runs": _false_rates([o for o in outcomes if o["fault_kind"] == "healthy"]),
        "by_loss": {k: _group(by_loss[k]) for k in loss_keys},
        "cells": {k: {**_group(v), "faults": sorted({o["fault"] for o in v})} for k, v in sorted(by_cell.items())},
        "hulls": [{"vessel": c.vessel.name, "plant": _perturbation(c), "learned": _learned(c)} for c in commissioned],
        "runs": outcomes,
    }


def _loss_order(label: str) -> tuple:
    if label == "healthy":
        return (0, 0.0)
    if label == "dead":
        return (2, 1.0)
    kind, loss = label.split()
    return (1 if kind == "step" else 3, float(loss))


def _perturbation(c: Commissioned) -> dict:
    h = c.vessel.hull
    return {name: round(getattr(h, name), 4) for name in h.__slots__}


def _learned(c: Commissioned) -> dict:
    p = c.hull
    return {
        name: round(getattr(p, name), 4)
        for name in ("d_u_nspm", "d_uu_ns2pm2", "surge_bias_n", "m33_kgm2", "d_r_nms", "d_rr_nms2", "d_ruu_ns3pm")
    }


def _fmt(value, unit="", digits=2):
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}{unit}"
    return f"{value}{unit}"


def format_table(report: dict) -> str:
    c = report["campaign"]
    com = c["commissioning"]
    lines = [
        f"propwatch evaluate: {c['size']} campaign, seed {c['seed']}: {c['runs']} runs on {c['vessels']} vessels,"
        f" {c['vessel_hours']:.2f} vessel-hours ({c['healthy_vessel_hours']:.2f} healthy)",
        f"hulls learned once per vessel from {com['duration_s']:g} s of {com['manoeuvre']} in a {com['sea']} sea,"
        f" leg speeds {', '.join(f'{s:g}' for s in com['leg_speeds_mps'])} m/s"
        f" (SOG {com['sog_range_mps'][0]:.2f}-{com['sog_range_mps'][1]:.2f} m/s)",
        "",
        f"{'target':<40} {'figure':>12} {'target':>8} {'margin':>9}  result",
    ]
    for t in report["targets"]:
        lines.append(
            f"{t['name']:<40} {_fmt(t['figure']):>12} {_fmt(t['target']):>8} {_fmt(t['margin']):>9}  "
            f"{'met' if t['met'] else 'MISSED'}"
        )
        lines.append(f"    {t['description']} [{t['unit']}]")
        if t["name"] == "dead_propeller_critical_10s":
            lines.append(
                f"    firing delay median {_fmt(t['firing_delay_s']['median'], ' s')},"
                f" p90 {_fmt(t['firing_delay_s']['p90'], ' s')}; missed {t['missed']} of {t['runs']}"
            )
        if t["name"] == "one_sided_20pct_detected_30s":
            lines.append(f"    other side alerted in {t['other_side_alerted']} of {t['runs']} runs")
            worst = sorted(t["groups"].items(), key=lambda kv: -(kv[1]["median_s"] or math.inf))[:3]
            lines.append("    slowest groups: " + "; ".join(f"{k} {_fmt(v['median_s'], ' s')}" for k, v in worst))
        if t["name"] == "loss_10_12pct_estimated_not_alerted":
            lines.append(f"    {t['within']} of {t['runs']} runs within; alerted in {t['alerted_runs']}")
        if t["name"] == "fouling_both_efficiency_not_propeller":
            lines.append(
                f"    efficiency raised in {t['efficiency_raised']} of {t['runs']};"
                f" propeller_loss in {t['runs_with_propeller_loss']} runs"
            )
        if t["note"]:
            lines.append(f"    note: {t['note']}")
    lines += [
        "",
        f"{'loss':<16} {'runs':>5} {'pend med':>9} {'pend p90':>9} {'fire med':>9} {'fire p90':>9} {'missed':>6}"
        f" {'err mean':>9} {'err std':>8} {'healthy':>8} {'FA/vh':>7}",
    ]
    for key, g in report["by_loss"].items():
        fa = sum(g["false_alarms_per_vessel_hour"][k] or 0.0 for k in metrics.KINDS)
        lines.append(
            f"{key:<16} {g['runs']:>5} {_fmt(g['pending_delay_s']['median'], 's', 1):>9}"
            f" {_fmt(g['pending_delay_s']['p90'], 's', 1):>9} {_fmt(g['firing_delay_s']['median'], 's', 1):>9}"
            f" {_fmt(g['firing_delay_s']['p90'], 's', 1):>9} {_fmt(g['missed']):>6}"
            f" {_fmt(g['estimate_error']['mean'], '', 3):>9} {_fmt(g['estimate_error']['std'], '', 3):>8}"
            f" {_fmt(g['healthy_side_error']['mean'], '', 3):>8} {fa:>7.2f}"
        )
        if "first_kind_fired" in g:
            lines.append(f"{'':<16} first to fire: {g['first_kind_fired']}")
    o = report["overall"]
    lines += [
        "",
        f"false alarms per vessel-hour, all runs ({o['vessel_hours']:.2f} h): "
        + ", ".join(f"{k} {_fmt(v, '', 3)}" for k, v in o["false_alarms_per_vessel_hour"].items()),
        "err: faulty side's estimate - truth over each run's last 60 s (mean over runs, std across runs);"
        " healthy: the other side's; FA/vh: false alarms per vessel-hour",
    ]
    if "wall_s" in report:
        lines.append(f"wall {report['wall_s']:.1f} s, cpu {report['cpu_s']:.1f} s")
    return "\n".join(lines) + "\n"
