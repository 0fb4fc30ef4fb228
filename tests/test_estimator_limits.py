"""What one vessel may cost a worker (issue 13), in the core without a network: a flood is
refused and counted before the twin, a backlog waits its turn, the other vessels are stepped in
every step, and what a cache gives back after a cut passes whole."""

from schemas.codec import JSON, VESSEL_MESSAGE_MAX_BYTES, encode
from schemas.messages import FaultEstimate, GnssFix
from services.estimator.budget import admit, capacity, full_budget
from services.estimator.core import EstimatorCore, VesselLimits
from services.twin.checks import CLOCK_RESTART_AFTER


def fix_sample(vessel: str, t_s: float, seq: int) -> tuple[str, bytes, str]:
    fix = GnssFix(t_s=t_s, lat_deg=63.43 + 1e-6 * seq, lon_deg=10.40, sog_mps=1.5, cog_deg=0.0, seq=seq)
    return f"fleet/{vessel}/gnss", encode(fix, JSON), JSON


def fixes(vessel: str, n: int, hz: float, t0_s: float = 1000.0, seq0: int = 0) -> list[tuple[str, bytes, str]]:
    return [fix_sample(vessel, t0_s + k / hz, seq0 + k) for k in range(n)]


def estimated(out, vessel: str) -> list[float]:
    return [m.t_s for v, m in out if v == vessel and isinstance(m, FaultEstimate)]


def refused(core: EstimatorCore, vessel: str) -> dict[str, int]:
    return core.health_message(vessel, None).rejected


def test_a_flood_is_refused_before_the_twin_and_the_other_vessel_is_stepped_at_once():
    core = EstimatorCore("w", publish_period_s=0.0)
    core.ingest_fixes(fixes("flood", 50_000, hz=1000.0), 0.0)  # 50 vessel seconds crowded with fixes
    core.ingest_fixes([fix_sample("calm", 1000.0, 0)], 0.0)
    out = core.step(0.0)
    assert estimated(out, "calm") == [1000.0]  # in the first step, behind 50 000 fixes
    limits = core.limits
    admitted = int(limits.fix_rate_hz * limits.burst_s) + int(
        49.999 * limits.fix_rate_hz
    )  # the burst, then whole tokens earned
    assert refused(core, "flood") == {"rate_limited": 50_000 - admitted}
    # every admitted fix is stepped, a round cap a step: nothing accepted is lost
    steps = 1
    while core.vessels["flood"].fixes < admitted:
        core.step(0.0)
        steps += 1
    assert core.vessels["flood"].fixes == admitted and steps == -(-admitted // limits.rounds)


def test_a_backlog_waits_its_turn_while_another_vessel_is_estimated_every_step():
    """The 3 000 fixes a vessel's cache gives back after a 10-minute cut, at once: none refused,
    stepped in order a few a step, and a live vessel's fix of each step is estimated in it."""
    core = EstimatorCore("w", publish_period_s=0.0)
    core.ingest_fixes(fixes("back", 3000, hz=5.0), 0.0)
    stepped, k = [], 0
    while core.vessels["back"].fixes < 3000:
        core.ingest_fixes([fix_sample("live", 1000.0 + 0.2 * k, k)], 0.0)
        out = core.step(0.0)
        assert estimated(out, "live") == [1000.0 + 0.2 * k]
        assert len(estimated(out, "back")) <= core.limits.rounds
        stepped += estimated(out, "back")
        k += 1
    assert stepped == sorted(stepped) and len(stepped) == 3000
    assert refused(core, "back") == {} and core.vessels["back"].lost_by_seq == 0


def test_a_vessel_may_have_so_many_messages_waiting():
    core = EstimatorCore("w", limits=VesselLimits(backlog=100))
    core.ingest_fixes(fixes("v", 130, hz=5.0), 0.0)  # within the rate, beyond the backlog
    assert refused(core, "v") == {"backlog_full": 30}
    core.step(0.0)  # a round cap of fixes goes: as many may come again
    core.ingest_fixes(fixes("v", 20, hz=5.0, t0_s=2000.0, seq0=130), 0.0)
    assert refused(core, "v") == {"backlog_full": 30 + 20 - core.limits.rounds}


def test_an_oversized_fix_is_refused_unread():
    core = EstimatorCore("w")
    key, payload, encoding = fix_sample("v", 1000.0, 0)
    padded = payload[:-1] + b" " * VESSEL_MESSAGE_MAX_BYTES + b"}"  # valid JSON, too large
    core.ingest_fixes([(key, padded, encoding), (key, payload, encoding)], 0.0)
    core.step(0.0)
    assert refused(core, "v") == {"oversized": 1} and core.vessels["v"].fixes == 1


def test_the_budget_counts_vessel_time_and_follows_a_clock_restart():
    budget, rate, burst = full_budget(5.0, 2.0), 5.0, capacity(5.0, 2.0)
    assert [admit(budget, 100.0, rate, burst) for _ in range(11)] == [True] * 10 + [False]  # a burst of 2 s
    assert admit(budget, 100.2, rate, burst) and not admit(budget, 100.2, rate, burst)  # 0.2 s buys one
    # a clock that moved back: older messages refill nothing, until as many in a row as
    # restart the twin's clock; then the bucket counts from the new time
    budget = full_budget(5.0, 2.0)
    admit(budget, 100.0, rate, burst)
    older = [admit(budget, 10.0 + 0.25 * k, rate, burst) for k in range(CLOCK_RESTART_AFTER + 20)]
    assert older[:9] == [True] * 9 and not any(older[9:CLOCK_RESTART_AFTER])
    assert all(older[CLOCK_RESTART_AFTER:])
