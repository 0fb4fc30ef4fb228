"""`propwatch evaluate`: the small campaign end to end (real simulator, twin and alert rule),
and the pure metric functions on hand-built alert sequences."""

import dataclasses
import io
import json
import math
import sys

import numpy as np
import pytest

from services.cli import build_parser
from services.evaluate_cli import run_evaluate
from services.evaluation import metrics
from services.evaluation.campaign import FaultSpec, build_campaign
from services.evaluation.report import build_report
from services.evaluation.runner import run_campaign

TARGETS = {
    "healthy_no_false_propeller_loss",
    "one_sided_20pct_detected_30s",
    "loss_10_12pct_estimated_not_alerted",
    "dead_propeller_critical_10s",
    "fouling_both_efficiency_not_propeller",
}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """The small campaign through the CLI function: (printed JSON, --out report, plot path)."""
    tmp = tmp_path_factory.mktemp("evaluate")
    out, plot = tmp / "report.json", tmp / "delay.png"
    args = build_parser().parse_args(
        ["evaluate", "--size", "small", "--seed", "7", "--json", "--out", str(out), "--plot", str(plot)]
    )
    stdout, stderr = io.StringIO(), io.StringIO()
    assert run_evaluate(args, stdout, stderr) == 0
    assert stderr.getvalue() == ""  # no progress line with --json (nor off a terminal)
    return json.loads(stdout.getvalue()), json.loads(out.read_text()), plot


def _run(report, **where):
    found = [r for r in report["runs"] if all(r[k] == v for k, v in where.items())]
    assert found, where
    return found[0]


def test_json_has_every_target_with_its_figures(small):
    printed, full, _ = small
    assert {t["name"] for t in printed["targets"]} == TARGETS
    for t in printed["targets"]:
        assert {"figure", "target", "met", "margin", "unit", "description"} <= t.keys()
        assert isinstance(t["met"], bool) and t["target"] is not None
    by_name = {t["name"]: t for t in printed["targets"]}
    assert by_name["dead_propeller_critical_10s"]["firing_delay_s"]["n"] >= 1
    assert "impossible by construction" in by_name["dead_propeller_critical_10s"]["note"]
    assert by_name["healthy_no_false_propeller_loss"]["vessel_hours"] > 0
    campaign = printed["campaign"]
    assert campaign["size"] == "small" and campaign["vessel_hours"] > 0.1 and campaign["runs"] >= 6
    assert campaign["commissioning"]["leg_speeds_mps"][0] < campaign["commissioning"]["leg_speeds_mps"][-1]
    assert printed["wall_s"] > 0 and printed["cpu_s"] > 0
    assert "runs" not in printed and len(full["runs"]) == campaign["runs"]
    assert {"step 0.50", "step 0.12", "dead", "foul-both 0.25", "healthy"} <= printed["by_loss"].keys()


def test_a_big_loss_is_found_on_its_side_and_a_healthy_run_raises_nothing(small):
    """A twin that always said 0 would miss the loss; one that always said 0.5 would alert the
    healthy run (common loss 0.5) and see nothing one-sided in the faulty one."""
    _, report, _ = small
    lossy = _run(report, fault="step 0.50", sea="calm", speed="cruise")
    side, other = lossy["side"], "stbd" if lossy["side"] == "port" else "port"
    assert not lossy["missed"] and lossy["firing_delay_s"] is not None and lossy["firing_delay_s"] < 60.0
    assert lossy["faulty_side_alerted"] and lossy["other_side_silent"]
    assert lossy["false_alarms"] == {"propeller_loss": 0, "propulsion_efficiency": 0}
    assert abs(lossy["final_estimate"][side] - 0.5) < 0.1
    assert abs(lossy["final_estimate"][other]) < 0.1

    healthy = _run(report, fault="healthy", sea="calm")
    assert healthy["alerts_fired"] == 0
    assert healthy["false_alarms"] == {"propeller_loss": 0, "propulsion_efficiency": 0}
    assert all(abs(healthy["final_estimate"][s]) < 0.1 for s in ("port", "stbd"))
    assert healthy["fixes"] > 0.9 * healthy["duration_s"] * 5.0 * 0.9


def test_the_plot_is_a_png(small):
    _, _, plot = small
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_same_seed_same_figures():
    """A trimmed campaign (one vessel, two runs) run twice gives the same report."""
    full = build_campaign("small", seed=3)
    trimmed = dataclasses.replace(
        full,
        vessels=full.vessels[:1],
        runs=tuple(dataclasses.replace(r, duration_s=120.0) for r in full.runs[:3] if r.vessel == 0),
    )

    def figures():
        report = build_report(trimmed, *run_campaign(trimmed))
        return json.dumps(report, sort_keys=True)

    first = figures()
    assert first == figures()
    assert build_campaign("small", seed=3) == full != build_campaign("small", seed=4)


def test_plot_without_matplotlib_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    args = build_parser().parse_args(["evaluate", "--plot", "x.png"])
    with pytest.raises(ValueError, match=r"pip install propwatch\[evaluate\]"):
        run_evaluate(args, io.StringIO(), io.StringIO())


# the pure metrics, on hand-built alert sequences (t_s from the run's start)

PORT_30 = FaultSpec("step", "port", 0.30, start_s=60.0)
DEAD_STBD = FaultSpec("dead", "stbd", 1.0, start_s=60.0)
BOTH = FaultSpec("foul-both", "both", 0.25, start_s=60.0, end_s=1260.0)
HEALTHY = FaultSpec("healthy")


def test_detection_delays_from_onset_of_the_right_kind_side_and_level():
    seq = [
        (61.0, "propeller_loss", "stbd", "warning", "pending"),  # wrong side
        (64.0, "propeller_loss", "port", "warning", "pending"),
        (66.0, "propeller_loss", "port", "warning", "resolved"),  # dropped back: pending announced resolved
        (70.0, "propeller_loss", "port", "warning", "pending"),
        (80.0, "propeller_loss", "port", "warning", "firing"),
    ]
    d = metrics.detection(PORT_30, seq)
    assert d.expected and not d.missed
    assert d.pending_delay_s == pytest.approx(4.0) and d.firing_delay_s == pytest.approx(20.0)
    dead = [
        (61.0, "propeller_loss", "stbd", "warning", "pending"),
        (62.5, "propeller_loss", "stbd", "critical", "pending"),
        (71.0, "propeller_loss", "stbd", "warning", "firing"),
        (72.5, "propeller_loss", "stbd", "critical", "firing"),
    ]
    d = metrics.detection(DEAD_STBD, dead)
    assert (d.pending_delay_s, d.firing_delay_s) == (pytest.approx(2.5), pytest.approx(12.5))
    assert (d.warning_pending_delay_s, d.warning_firing_delay_s) == (pytest.approx(1.0), pytest.approx(11.0))
    assert metrics.detection(FaultSpec("step", "port", 0.10, 60.0), []).expected is False


def test_missed_when_the_right_alert_never_fires():
    only_pending = [(65.0, "propeller_loss", "port", "warning", "pending")]
    d = metrics.detection(PORT_30, only_pending)
    assert d.missed and d.firing_delay_s is None and d.pending_delay_s == pytest.approx(5.0)
    wrong_side = [(70.0, "propeller_loss", "stbd", "warning", "firing")]
    assert metrics.detection(PORT_30, wrong_side).missed
    before_onset = [(30.0, "propeller_loss", "port", "warning", "firing")]
    assert metrics.detection(PORT_30, before_onset).missed
    # fouling of both sides: propulsion_efficiency is the right kind; a propeller_loss does not count
    assert metrics.detection(BOTH, [(300.0, "propeller_loss", "port", "warning", "firing")]).missed
    assert not metrics.detection(BOTH, [(300.0, "propulsion_efficiency", None, "warning", "firing")]).missed


def test_false_alarm_attribution():
    fire = [
        (10.0, "propeller_loss", "port", "warning", "firing"),
        (20.0, "propulsion_efficiency", None, "warning", "firing"),
        (25.0, "propeller_loss", "port", "warning", "pending"),  # pending is no alarm
    ]
    assert metrics.false_alarms(HEALTHY, fire) == {"propeller_loss": 1, "propulsion_efficiency": 1}
    one_sided = [
        (30.0, "propeller_loss", "port", "warning", "firing"),  # before onset: false
        (70.0, "propeller_loss", "port", "warning", "firing"),  # the fault: right
        (71.0, "propeller_loss", "port", "critical", "firing"),  # the fault, critical too: right
        (75.0, "propeller_loss", "stbd", "warning", "firing"),  # healthy side: false
        (80.0, "propulsion_efficiency", None, "warning", "firing"),  # not this kind: false
    ]
    assert metrics.false_alarms(PORT_30, one_sided) == {"propeller_loss": 2, "propulsion_efficiency": 1}
    assert not metrics.other_side_silent(PORT_30, one_sided) and metrics.alerted_side(PORT_30, one_sided)
    fouled = [
        (300.0, "propulsion_efficiency", None, "warning", "firing"),
        (400.0, "propeller_loss", "stbd", "warning", "firing"),
    ]
    assert metrics.false_alarms(BOTH, fouled) == {"propeller_loss": 1, "propulsion_efficiency": 0}
    assert metrics.first_kind_fired(BOTH, fouled) == "propulsion_efficiency"
    assert metrics.first_kind_fired(BOTH, fouled[::-1][:1]) == "propeller_loss:stbd"


def test_final_error_and_quantiles():
    t = np.arange(0.0, 300.0, 1.0)
    loss = np.stack([np.where(t >= 240.0, 0.32, 0.0), np.full_like(t, 0.01)], axis=1)
    truth = np.stack([np.full_like(t, 0.30), np.zeros_like(t)], axis=1)
    (pm, ps), (sm, ss) = metrics.final_error(t, loss, truth, end_s=300.0, window_s=60.0)
    assert pm == pytest.approx(0.02) and ps == pytest.approx(0.0, abs=1e-12)
    assert sm == pytest.approx(0.01)
    assert all(math.isnan(v) for pair in metrics.final_error(t, loss, truth, 1000.0, 60.0) for v in pair)
    assert metrics.quantiles([10.0, 20.0, 30.0]) == {"n": 3, "median": 20.0, "p90": 28.0}
    assert metrics.quantiles([10.0], missed=2)["median"] is None  # most runs missed: no median
    assert metrics.quantiles([10.0, 12.0], missed=1)["median"] == 12.0
    assert metrics.quantiles([]) == {"n": 0, "median": None, "p90": None}
