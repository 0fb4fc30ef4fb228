"""The aggregator's rules without a network, over a real SQLite journal."""

import pytest

from schemas.messages import FaultEstimate, GnssQuality, LinkHealth, VesselHealth
from services.aggregator.core import AggregatorCore
from services.aggregator.journal import Journal


def estimate(t, port=0.0, stbd=0.0, vessel="v1", excited=True):
    common = min(max(port, 0), max(stbd, 0))
    return FaultEstimate(t_s=t, vessel=vessel, model="otter", status="ok", port_loss=port, stbd_loss=stbd,
                         port_loss_std=0.01, stbd_loss_std=0.01, common_loss=common, port_one_sided=max(port, 0) - common,
                         stbd_one_sided=max(stbd, 0) - common, port_excited=excited, stbd_excited=excited,
                         port_excitation=1e4, stbd_excitation=1e4)  # fmt: skip


def health(t, resets=0, fix="gps", hdop=1.0, vessel="v1"):
    return VesselHealth(t_s=t, vessel=vessel, link=LinkHealth(last_fix_age_s=0.1, fix_rate_hz=5.0, fixes=1, lost_by_seq=0),
                        gnss=GnssQuality(fix=fix, hdop=hdop), estimator_status="ok", model="otter", hull="book",
                        resets=resets, rejected={})  # fmt: skip


@pytest.fixture
def journal(tmp_path):
    j = Journal(str(tmp_path / "alerts.sqlite"))
    yield j
    j.close()


def feed(core, values, t0=0.0, wall0=1000.0, **kw):
    out = []
    for i, (port, stbd) in enumerate(values):
        core.on_fix_arrival(kw.get("vessel", "v1"), wall0 + i)
        out += core.on_fault(estimate(t0 + i, port, stbd, **kw), wall0 + i)
    return out


def states(alerts):
    return [(a.kind, a.side, a.level, a.state) for a in alerts]


def test_a_one_sided_loss_goes_pending_then_fires_after_for_s_then_resolves(journal):
    core = AggregatorCore(journal)
    out = feed(core, [(0.3, 0.0)] * 12 + [(0.05, 0.0)] * 12)
    assert states(out) == [
        ("propeller_loss", "port", "warning", "pending"),
        ("propeller_loss", "port", "warning", "firing"),
        ("propeller_loss", "port", "warning", "resolved"),
    ]
    assert out[1].t_s - out[1].since_s == pytest.approx(10.0)
    assert [a.state for _, a in journal.since()] == ["pending", "firing", "resolved"]  # journaled


def test_a_loss_on_both_sides_is_efficiency_not_a_propeller(journal):
    out = feed(AggregatorCore(journal), [(0.2, 0.2)] * 12)
    assert {(a.kind, a.state) for a in out} == {("propulsion_efficiency", "pending"), ("propulsion_efficiency", "firing")}


def test_a_dip_before_for_s_cancels_and_without_excitation_nothing_fires(journal):
    core = AggregatorCore(journal)
    out = feed(core, [(0.3, 0.0)] * 5 + [(0.0, 0.0)] + [(0.3, 0.0)] * 5)
    assert [a.state for a in out] == ["pending", "resolved", "pending"]
    assert feed(AggregatorCore(journal), [(0.5, 0.0)] * 20, t0=100.0, vessel="v2", excited=False) == []


def test_stale_suspends_a_firing_alert_holds_back_new_ones_and_they_fire_on_return(journal):
    core = AggregatorCore(journal, stale_s=5.0, link_lost_s=20.0)
    feed(core, [(0.3, 0.0)] * 12)  # firing; last fix at wall 1011
    out = core.tick(1017.0)
    assert states(out) == [("link_lost", None, "warning", "stale"), ("propeller_loss", "port", "warning", "stale")]
    # estimates that were on their way are still judged (the loss turned out to be on both
    # sides: port's one-sided part clears on evidence); what would fire is held back as stale
    late = [a for i in range(12) for a in core.on_fault(estimate(12.0 + i, 0.3, 0.6), 1018.0)]
    assert states(late) == [
        ("propeller_loss", "stbd", "warning", "pending"), ("propulsion_efficiency", None, "warning", "pending"),
        ("propeller_loss", "port", "warning", "resolved"), ("propeller_loss", "stbd", "warning", "stale"),
        ("propulsion_efficiency", None, "warning", "stale"),
    ]  # fmt: skip
    assert states(core.tick(1032.0)) == [("link_lost", None, "critical", "firing")]
    back = core.on_fix_arrival("v1", 1040.0)
    assert states(back) == [("link_lost", None, "warning", "resolved"), ("link_lost", None, "critical", "resolved"),
                            ("propeller_loss", "stbd", "warning", "firing"), ("propulsion_efficiency", None, "warning", "firing")]  # fmt: skip
    assert back[2].since_s == 12.0  # the alert that was held back, with its own start


def test_a_vanished_liveliness_token_is_stale_at_once(journal):
    core = AggregatorCore(journal)
    feed(core, [(0.0, 0.0)] * 3)
    assert states(core.on_alive("v1", False, 1003.5)) == [("link_lost", None, "warning", "stale")]
    assert core.status(1004.0).vessels[0].stale


def test_restart_restores_active_alerts_and_raises_nothing_twice(tmp_path):
    path = str(tmp_path / "alerts.sqlite")
    first = AggregatorCore(Journal(path))
    feed(first, [(0.3, 0.0)] * 12)
    first.journal.close()
    again = AggregatorCore(Journal(path))
    assert list(again.active) == ["v1/propeller_loss/port/warning"]
    assert feed(again, [(0.3, 0.0)] * 10, t0=12.0, wall0=1012.0) == []  # still firing: silent
    resolved = feed(again, [(0.0, 0.0)] * 12, t0=22.0, wall0=1022.0)
    assert states(resolved) == [("propeller_loss", "port", "warning", "resolved")]
    again.journal.close()


def test_gnss_degraded_and_estimator_reset_from_health(journal):
    core = AggregatorCore(journal, clear_s=5.0)
    out = []
    for i in range(12):
        core.on_fix_arrival("v1", 1000.0 + i)
        out += core.on_health(health(float(i), fix="none"), 1000.0 + i)
    assert states(out)[-1] == ("gnss_degraded", None, "warning", "firing")
    reset = core.on_health(health(12.0, resets=1), 1012.0)
    assert ("estimator_reset", None, "warning", "firing") in states(reset)
    later = core.on_health(health(18.0, resets=1), 1018.0)
    assert ("estimator_reset", None, "warning", "resolved") in states(later)


def test_silenced_vessels_are_marked_and_still_journaled(journal):
    core = AggregatorCore(journal, silenced=["v1"])
    out = feed(core, [(0.3, 0.0)] * 12)
    assert out and all(a.silenced for a in out)
    assert len(journal.since()) == len(out)


def test_status_lists_vessels_with_their_active_alerts(journal):
    core = AggregatorCore(journal)
    feed(core, [(0.3, 0.0)] * 12)
    feed(core, [(0.0, 0.0)] * 3, vessel="v2")
    status = core.status(2000.0)
    assert [v.vessel for v in status.vessels] == ["v1", "v2"]
    assert [a.state for a in status.vessels[0].alerts] == ["firing"] and status.vessels[1].alerts == []
    assert [v.vessel for v in core.status(2000.0, "v2").vessels] == ["v2"]


def test_a_restart_does_not_raise_estimator_reset_again_and_restored_vessels_can_go_stale(tmp_path):
    path = str(tmp_path / "alerts.sqlite")
    first = AggregatorCore(Journal(path))
    feed(first, [(0.3, 0.0)] * 12)
    first.on_health(health(12.0, resets=0), 1012.0)
    assert states(first.on_health(health(13.0, resets=3), 1013.0))[-1] == ("estimator_reset", None, "warning", "firing")
    first.journal.close()
    again = AggregatorCore(Journal(path), stale_s=5.0, started_wall_s=2000.0)
    assert again.on_health(health(14.0, resets=3), 2000.5) == []  # the same three resets: a baseline
    out = again.tick(2006.0)  # nothing heard of it since the restart: it goes stale
    assert ("link_lost", None, "warning", "stale") in states(out)
    assert ("propeller_loss", "port", "warning", "stale") in states(out)
    again.journal.close()
