"""The batched fleet equals each vessel's twin on its own."""

import numpy as np
import pytest

from services.twin.fleet import Fleet
from services.twin.scenarios import parse_fault, s_turn_path, straight_path
from services.twin.simulator import SimConfig, simulate
from services.twin.twin import FixRejected, Twin, TwinConfig

OTTER = TwinConfig(model="otter")


def fix_kwargs(log, i, commands=True):
    kwargs = {k: float(log[k][i]) for k in ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg")}
    if commands:
        kwargs["commands"] = (float(log["port_rpm_cmd"][i]), float(log["stbd_rpm_cmd"][i]))
    return kwargs


@pytest.fixture(scope="module")
def logs():
    return {
        "a": simulate(SimConfig(straight_path(), duration_s=60.0, faults=[parse_fault("port:0.3@20")], seed=1)),
        "b": simulate(SimConfig(s_turn_path(), duration_s=60.0, seed=2)),
        "c": simulate(SimConfig(straight_path(30.0), duration_s=60.0, seed=3)),
    }


def test_a_fleet_step_equals_each_twin_alone(logs):
    fleet, alone = Fleet(), {}
    for vessel in logs:
        config = TwinConfig() if vessel == "c" else OTTER  # two models: two banks
        fleet.add(vessel, config)
        alone[vessel] = Twin(config)
    events = [(v, fix_kwargs(log, i, commands=(v != "c"))) for i in range(len(logs["a"]["t_s"])) for v, log in logs.items()]
    sizes = np.random.default_rng(0).integers(1, 8, len(events))  # batches of 1 to 7 fixes,
    start = 0  # often with one vessel twice: stepped in order, one round after the other
    for size in sizes:
        batch = events[start : start + size]
        start += size
        for (vessel, est), (_, kwargs) in zip(fleet.feed(batch), batch):
            ref = alone[vessel].feed(**kwargs).theta
            assert est.theta == pytest.approx(ref, abs=1e-12)
    for vessel, twin in fleet.twins.items():
        ref = alone[vessel]
        np.testing.assert_allclose(twin.bank.x[twin.slot], ref.bank.x[ref.slot], rtol=0, atol=1e-9)
        assert twin.bank.theta[twin.slot].tolist() != [0.0, 0.0]


def test_rejections_stay_with_their_vessel(logs):
    fleet = Fleet()
    fleet.add("a", OTTER)
    fleet.add("b", OTTER)
    first = fleet.feed([("a", fix_kwargs(logs["a"], 0)), ("b", fix_kwargs(logs["b"], 0))])
    bad = dict(fix_kwargs(logs["a"], 1), lat_deg=float("nan"))
    out = fleet.feed([("a", bad), ("b", fix_kwargs(logs["b"], 1))])
    assert isinstance(out[0][1], FixRejected) and out[0][1].reason == "non_finite"
    assert out[1][1].t_s == pytest.approx(logs["b"]["t_s"][1])
    assert fleet.twins["a"].rejections == {"non_finite": 1} and not fleet.twins["b"].rejections
    assert [v for v, _ in first] == ["a", "b"]


def test_a_vessel_that_leaves_frees_its_slot(logs):
    fleet = Fleet()
    fleet.add("a", OTTER)
    fleet.feed([("a", fix_kwargs(logs["a"], 0))])
    bank, slot = fleet.twins["a"].bank, fleet.twins["a"].slot
    fleet.remove("a")
    assert not bank.active[slot]
    fleet.add("a", OTTER, theta0=(0.3, 0.0))  # warm start on return
    est = fleet.feed([("a", fix_kwargs(logs["a"], 1))])[0][1]
    assert est.theta == {"port": 0.3, "stbd": 0.0}
