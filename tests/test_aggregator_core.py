"""The aggregator's rules without a network, over a real SQLite journal."""

import random

import pytest

from schemas.codec import JSON, MSGPACK, decode, encode
from schemas.messages import GnssQuality, LinkHealth, VesselHealth, VesselStatus
from services.aggregator.core import AggregatorCore
from services.aggregator.journal import Journal
from services.commands import fleet_table
from tests.cores import estimate


def health(t, resets=0, fix="gps", hdop=1.0, vessel="v1"):
    return VesselHealth(
        t_s=t,
        vessel=vessel,
        link=LinkHealth(last_fix_age_s=0.1, fix_rate_hz=5.0, fixes=1, lost_by_seq=0),
        gnss=GnssQuality(fix=fix, hdop=hdop),
        estimator_status="ok",
        model="otter",
        hull="book",
        resets=resets,
        rejected={},
    )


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
    assert {(a.kind, a.state) for a in out} == {
        ("propulsion_efficiency", "pending"),
        ("propulsion_efficiency", "firing"),
    }


@pytest.mark.parametrize("status", ["hull_out_of_range", "current_unknown"])
def test_beyond_the_hulls_learned_speeds_a_common_loss_is_not_judged_a_one_sided_one_is(journal, status):
    # out there a drag mismatch reads as a loss on both sides, and a weave through a current the
    # twin has not found yet moves both: only the one-sided part is judged
    out = feed(AggregatorCore(journal), [(0.45, 0.2)] * 12, status=status)
    assert {(a.kind, a.side, a.level, a.state) for a in out} == {
        ("propeller_loss", "port", "warning", "pending"),
        ("propeller_loss", "port", "warning", "firing"),
    }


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
        ("propeller_loss", "stbd", "warning", "pending"),
        ("propulsion_efficiency", None, "warning", "pending"),
        ("propeller_loss", "port", "warning", "resolved"),
        ("propeller_loss", "stbd", "warning", "stale"),
        ("propulsion_efficiency", None, "warning", "stale"),
    ]
    assert states(core.tick(1032.0)) == [("link_lost", None, "critical", "firing")]
    back = core.on_fix_arrival("v1", 1040.0)
    assert states(back) == [  # resumed first: under an inhibiting link_lost, never active and stale
        ("propeller_loss", "stbd", "warning", "firing"),
        ("propulsion_efficiency", None, "warning", "firing"),
        ("link_lost", None, "warning", "resolved"),
        ("link_lost", None, "critical", "resolved"),
    ]
    assert back[0].since_s == 12.0  # the alert that was held back, with its own start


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


def fixes(core, wall0, seconds, vessel="v1", hz=4.0):
    """Fix arrivals alone (no estimate comes of them), each followed by a tick, as in the service
    loop; the last one at wall0 + seconds."""
    out = []
    for i in range(int(seconds * hz) + 1):
        wall = wall0 + i / hz
        out += core.on_fix_arrival(vessel, wall) + core.tick(wall)
    return out


def stalled(journal):
    return [a.state for _, a in journal.since() if a.kind == "estimator_stalled"]


def test_fixes_without_estimates_for_stalled_s_raise_estimator_stalled_and_an_estimate_resolves_it(journal):
    core = AggregatorCore(journal, stalled_s=10.0)
    feed(core, [(0.0, 0.0)] * 3)  # the last estimate at wall 1002 (vessel time 2)
    assert fixes(core, 1002.25, 9.75) == []  # the first fix since then at 1002.25, the latest at 1012
    out = fixes(core, 1012.25, 1.0)
    assert states(out) == [("estimator_stalled", None, "warning", "firing")]
    assert (out[0].value, out[0].threshold, out[0].t_s, out[0].since_s) == (10.0, 10.0, 2.0, 2.0)
    status = core.status(1013.5)
    assert status.vessels[0].stalled and [a.kind for a in status.vessels[0].alerts] == ["estimator_stalled"]
    assert fleet_table(status).splitlines()[1].split()[2] == "STALLED"
    assert states(core.on_fault(estimate(3.0), 1013.5)) == [("estimator_stalled", None, "warning", "resolved")]
    assert not core.status(1014.0).vessels[0].stalled
    assert stalled(journal) == ["firing", "resolved"]  # journaled, once each


def test_a_vessel_never_estimated_is_stalled_too(journal):
    core = AggregatorCore(journal, stalled_s=10.0)
    assert fixes(core, 1000.0, 9.75, vessel="v2") == []
    assert states(fixes(core, 1010.0, 0.0, vessel="v2")) == [("estimator_stalled", None, "warning", "firing")]


@pytest.mark.parametrize("cut_s", [9.5, 30.0])  # just short of stale_s, and long enough to go stale
def test_after_a_link_cut_the_first_live_fixes_are_no_stall_when_the_estimates_follow(journal, cut_s):
    core = AggregatorCore(journal, stale_s=10.0, stalled_s=10.0)
    feed(core, [(0.0, 0.0)] * 3)
    out = fixes(core, 1002.25, 0.75)  # fixes after the last estimate: the link goes before theirs comes
    out += [a for i in range(1, int(cut_s * 4)) for a in core.tick(1003.0 + i / 4)]  # no fix meanwhile
    back = 1003.0 + cut_s
    out += fixes(core, back, 1.0)  # live fixes; the estimator is still working off the backlog it recovered
    out += [a for i in range(int(cut_s) + 2) for a in core.on_fault(estimate(3.0 + i), back + 1.0)]
    for second in range(2, 30):  # and then it keeps up
        out += fixes(core, back + second - 0.75, 0.75) + core.on_fault(estimate(5.0 + cut_s + second), back + second)
    assert not [a for a in out if a.kind == "estimator_stalled"] and stalled(journal) == []
    assert {a.kind for a in out} == (set() if cut_s < 10.0 else {"link_lost"})


def test_no_stall_is_raised_while_stale(journal):
    core = AggregatorCore(journal, stale_s=10.0, link_lost_s=60.0, stalled_s=10.0)
    feed(core, [(0.0, 0.0)] * 3)
    assert fixes(core, 1002.25, 9.75) == []
    core.on_fix_arrival("v1", 1012.25)  # fixes for stalled_s, and in the same moment the token goes
    out = core.on_alive("v1", False, 1012.25)
    out += [a for i in range(240) for a in core.tick(1012.25 + i / 2)]
    assert states(out) == [("link_lost", None, "warning", "stale"), ("link_lost", None, "critical", "firing")]
    assert not core.status(1200.0).vessels[0].stalled


def test_a_cut_suspends_estimator_stalled_and_it_resumes_only_after_stalled_s_more_of_fixes(journal):
    core = AggregatorCore(journal, stale_s=10.0, stalled_s=10.0)
    feed(core, [(0.0, 0.0)] * 3)
    fixes(core, 1002.25, 10.0)  # firing since vessel time 2
    out = [a for i in range(1, 80) for a in core.tick(1012.25 + i / 4)]
    assert states(out) == [("link_lost", None, "warning", "stale"), ("estimator_stalled", None, "warning", "stale")]
    back = fixes(core, 1040.0, 9.75)  # back: the link alert clears, the stall stays suspended meanwhile
    assert states(back) == [("link_lost", None, "warning", "resolved")]
    again = fixes(core, 1050.0, 0.0)
    assert states(again) == [("estimator_stalled", None, "warning", "firing")] and again[0].since_s == 2.0
    assert stalled(journal) == ["firing", "stale", "firing"]


def test_a_restart_does_not_raise_estimator_stalled_twice(tmp_path):
    path = str(tmp_path / "alerts.sqlite")
    first = AggregatorCore(Journal(path), stalled_s=10.0)
    feed(first, [(0.0, 0.0)] * 3)
    assert states(fixes(first, 1002.25, 11.0))[-1] == ("estimator_stalled", None, "warning", "firing")
    first.journal.close()
    again = AggregatorCore(Journal(path), stalled_s=10.0, started_wall_s=1014.0)
    assert list(again.active) == ["v1/estimator_stalled/-/warning"] and again.status(1014.0).vessels[0].stalled
    assert fixes(again, 1014.0, 30.0) == []  # still no estimate: still the same alert, silent
    assert states(again.on_fault(estimate(3.0), 1044.5)) == [("estimator_stalled", None, "warning", "resolved")]
    assert stalled(again.journal) == ["firing", "resolved"]
    again.journal.close()


def test_an_older_aggregators_vessel_status_decodes_as_not_stalled():
    old = (
        b'{"vessel": "v1", "t_s": 1.0, "stale": false, "status": "ok", "model": "otter", "port_loss": 0.0,'
        b' "stbd_loss": 0.0, "alerts": []}'
    )
    assert decode(old, JSON, VesselStatus).stalled is False


def test_raw_samples_are_decoded_here_and_every_refusal_counted_by_reason(journal):
    core = AggregatorCore(journal)
    good = encode(estimate(0.0), JSON)
    assert core.ingest("fleet/v1/fault", good, JSON, 1000.0) == [] and core.vessels["v1"].estimate.t_s == 0.0
    core.ingest("fleet/v1/fault", b"{not json", JSON, 1000.0)
    core.ingest("fleet/v2/fault", good, JSON, 1000.0)  # names v1 on v2's key
    core.ingest("fleet/v1/health", encode(estimate(1.0), JSON), JSON, 1000.0)  # an estimate is not a health report
    core.ingest("fleet/Bad Vessel/fault", good, JSON, 1000.0)
    core.ingest("fleet/v1/alert", good, JSON, 1000.0)
    core.ingest("fleet/v1/fault", encode(estimate(float("nan")), MSGPACK), MSGPACK, 1000.0)
    assert set(core.refused.counts) == {
        "undecodable",
        "vessel_mismatch",
        "wrong_schema",
        "bad_vessel_id",
        "unexpected_topic",
        "non_finite",
    }
    assert sum(core.refused.counts.values()) == 6 and "v2" not in core.vessels


def test_a_token_that_goes_while_our_own_link_is_down_blames_no_vessel(journal):
    core = AggregatorCore(journal)
    core.ingest("fleet/v1/gnss", b"", "", 1000.0)
    assert core.ingest_alive("fleet/v1/alive", False, False, 1001.0) == [] and not core.vessels["v1"].stale
    assert states(core.ingest_alive("fleet/v1/alive", False, True, 1002.0)) == [("link_lost", None, "warning", "stale")]


def commits_of(journal) -> list[str]:
    """The COMMITs the journal's connection runs from now on."""
    seen: list[str] = []
    journal._db.set_trace_callback(lambda sql: seen.append(sql) if sql.strip().upper() == "COMMIT" else None)
    return seen


def test_a_step_journals_all_its_transitions_in_one_commit_and_the_outbox_has_them_only_after_it(tmp_path):
    path = str(tmp_path / "alerts.sqlite")
    core = AggregatorCore(Journal(path))
    core.outbox.due(0.0, True)  # what a crash left: nothing
    commits = commits_of(core.journal)
    fleet = [f"v{i}" for i in range(50)]
    made = []
    with core.step():
        for i in range(12):  # every vessel goes pending, then fires: 100 transitions in the step
            for vessel in fleet:
                made += core.on_fault(estimate(float(i), 0.3, 0.0, vessel=vessel), 1000.0 + i)
        assert commits == [] and core.outbox.due(1.0, True) == []  # nothing journaled yet: nothing to put
    assert len(made) == 100 and len(commits) == 1 and core.journal.commits == 1
    due = core.outbox.due(2.0, True)
    assert [(a.alert_id, a.state) for a in due] == [(a.alert_id, a.state) for a in made]  # in order
    fresh = Journal(path)  # another connection sees them all, committed
    assert [encode(a, JSON) for _, a in fresh.since()] == [encode(a, JSON) for a in made]
    assert len(fresh.unpublished()) == 100 and len(fresh.active()) == 50
    fresh.close()
    core.journal.close()


def test_a_step_that_ends_by_an_error_still_journals_what_the_core_took(journal):
    core = AggregatorCore(journal)
    with pytest.raises(RuntimeError), core.step():
        feed(core, [(0.3, 0.0)] * 12)
        raise RuntimeError("a bug in the loop")
    assert [a.state for _, a in journal.since()] == ["pending", "firing"]
    assert list(core.active) == ["v1/propeller_loss/port/warning"]


def test_outside_a_step_each_transition_is_its_own_commit(journal):
    core = AggregatorCore(journal)
    commits = commits_of(journal)
    feed(core, [(0.3, 0.0)] * 12)
    assert len(commits) == 2 and journal.commits == 2


def test_the_shortcut_for_a_vessel_at_rest_judges_as_the_rule_does(journal):
    # an estimate below every loss threshold is not handed to the trackers while they are all ok
    # or resolved: the same estimates through judge_estimate itself must make the same alerts
    from services.alerting.rule import LOSS_KINDS, AlertTracker, judge_estimate

    rng = random.Random(3)
    core = AggregatorCore(journal)
    reference = [AlertTracker(r) for r in core.rules if r.kind in LOSS_KINDS]
    made, expected = [], []
    for i in range(3000):
        high = rng.random() < 0.3  # runs of losses around the thresholds, and long quiet stretches
        port, stbd = (rng.uniform(0.0, 0.6), rng.uniform(0.0, 0.3)) if high else (rng.uniform(0, 0.1), 0.0)
        if rng.random() < 0.5:
            port, stbd = stbd, port
        est = estimate(
            float(i), port, stbd, excited=rng.random() < 0.9, status=rng.choice(["ok", "ok", "hull_out_of_range"])
        )
        made += core.on_fault(est, 1000.0 + i)
        expected += judge_estimate(reference, est)
    assert len(expected) > 100 and states(made) == states(expected)
    assert [(a.t_s, a.since_s, a.value) for a in made] == [(a.t_s, a.since_s, a.value) for a in expected]


def test_the_replies_of_aggregators_sharded_by_vessel_merge_into_one_fleet(tmp_path):
    from services.aggregator.core import merge_status

    shards = [AggregatorCore(Journal(str(tmp_path / f"shard-{k}.sqlite"))) for k in range(2)]
    for i, name in enumerate(["v3", "v1", "v2", "v4"]):
        feed(shards[i % 2], [(0.3 if name == "v2" else 0.0, 0.0)] * 12, vessel=name)
    feed(shards[1], [(0.0, 0.0)], t0=50.0, vessel="v1")  # v1 in both: the newer estimate wins
    merged = merge_status([shards[0].status(2000.0), shards[1].status(2001.0)])
    assert [v.vessel for v in merged.vessels] == ["v1", "v2", "v3", "v4"] and merged.wall_time_s == 2001.0
    assert merged.vessels[0].t_s == 50.0 and [a.state for a in merged.vessels[1].alerts] == ["firing"]
    assert merge_status([]).vessels == []
    for shard in shards:
        shard.journal.close()


def test_the_journal_is_told_what_is_out_once_a_second_not_once_a_step(tmp_path):
    core = AggregatorCore(Journal(str(tmp_path / "alerts.sqlite")))
    core.outbox.due(0.0, True)
    steps = [100.0 + i / 50 for i in range(150)]  # 3 s of loop steps at 50 Hz, a transition each
    for i, now in enumerate(steps):
        with core.step():
            core.on_fault(estimate(0.0, 0.3, vessel=f"v{i}"), now)
        assert len(core.outbox.due(now, True)) == 1
    appended = core.journal.commits
    assert appended == 150
    for now in steps:  # confirm_s later, each step finds puts that are out now
        core.outbox.due(now + core.outbox.confirm_s, True)
    assert core.journal.commits - appended <= 4  # once a second, not 150 times
    core.outbox.close()
    assert core.journal.unpublished() == []  # a clean stop tells it all
    core.journal.close()
