"""The batched AEKF against the paper's equations (services.twin.aekf_reference), against
itself one vessel at a time, and under bad input."""

from dataclasses import replace

import numpy as np
import pytest

from services.twin.aekf import AekfBank, AekfConfig, program_source
from services.twin.aekf_reference import AekfReference
from services.twin.models import MODELS, KinematicModel, OtterModel
from services.twin.straightline import SCALAR
from services.twin.twin import TUNING

MODEL = KinematicModel()


def random_run(rng, steps, vessels=1, u_mean=0.0, u_std=(0.5, 0.2)):
    """Measurements that wander like a slow boat (course kept inside (-pi, pi)) with random
    inputs and dt."""
    ys = np.empty((steps + 1, vessels, 4))
    ys[0] = rng.normal(0.0, 1.0, (vessels, 4)) * [5, 5, 0.3, 0.3] + [0, 0, 1.5, 0]
    for k in range(steps):
        ys[k + 1] = ys[k] + rng.normal(0.0, 1.0, (vessels, 4)) * [0.3, 0.3, 0.05, 0.02]
    us = u_mean + rng.normal(0.0, 1.0, (steps, vessels, 2)) * u_std
    dts = rng.uniform(0.05, 0.5, (steps, vessels))
    return ys, us, dts


@pytest.mark.parametrize("ordering", ["predictive", "paper"])
@pytest.mark.parametrize("adapt", [0.999, 1.0])
def test_bank_follows_the_papers_equations(ordering, adapt):
    config = AekfConfig(ordering=ordering, adapt=adapt, guard=False)
    ys, us, dts = random_run(np.random.default_rng(4), 300)
    reference = AekfReference(MODEL, config, ys[0, 0])
    bank = AekfBank(MODEL, config, capacity=1)
    slot = bank.add(ys[0, 0])
    for k in range(300):
        bank.step([slot], ys[k + 1], us[k], dts[k])
        reference.step(ys[k + 1, 0], us[k, 0], dts[k, 0])
        np.testing.assert_allclose(bank.theta[slot], reference.theta, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(bank.x[slot], reference.x, rtol=1e-9, atol=1e-9)


FLEET_CASES = {  # model, its inputs (mean, std), a tuning
    "kinematic-paper-tuning": (MODEL, (0.0, (0.5, 0.2)), AekfConfig()),
    "kinematic-paper-ordering": (MODEL, (0.0, (0.5, 0.2)), AekfConfig(ordering="paper")),
    "kinematic-no-guard": (MODEL, (0.0, (0.5, 0.2)), AekfConfig(guard=False)),
    "kinematic-twin-tuning": (MODEL, (0.0, (0.5, 0.2)), TUNING["kinematic"]),
    "otter-paper-tuning": (OtterModel(), (40.0, 20.0), AekfConfig()),
    "otter-twin-tuning": (OtterModel(), (40.0, 20.0), TUNING["otter"]),  # lambda per 0.2 s: dt in 0.05-0.5 s
    "otter-per-step": (OtterModel(), (40.0, 20.0), replace(TUNING["otter"], lam_dt_s=None)),
}


@pytest.mark.parametrize("case", FLEET_CASES)
def test_a_fleet_steps_as_the_papers_equations_do_vessel_by_vessel(case):
    """The bank over several vessels at once (consecutive, gathered and single-vessel steps) against
    one reference per vessel: every array it keeps and every step's result, the guard's
    partial and total freezes, forgetting and noise adaptation included."""
    model, (u_mean, u_std), config = FLEET_CASES[case]
    rng = np.random.default_rng(5)
    vessels, steps = 5, 200
    ys, us, dts = random_run(rng, steps, vessels, u_mean, u_std)
    us[40:70, ::2] = 0.0  # a pause: the excitation fades until the guard freezes theta and S
    us[100:160, 1::3, 1] = 0.0  # one input still: one direction excited, the other not
    extra = np.zeros((steps, vessels, model.n_measured))
    extra[120:180, 2::2, 3] = 1e4  # a course held at low speed is no measurement
    bank = AekfBank(model, config, capacity=vessels)
    slots = [bank.add(ys[0, v]) for v in range(vessels)]
    references = [AekfReference(model, config, ys[0, v]) for v in range(vessels)]
    frozen = partly = 0
    for k in range(steps):
        # not every vessel has a fix each time; one alone (every fifth step) runs the scalar program
        stepping = np.array([k % vessels]) if k % 5 == 0 else np.flatnonzero(rng.random(vessels) < 0.7)
        if not len(stepping):
            continue
        stepped = np.array(slots)[stepping]
        result = bank.step(stepped, ys[k + 1, stepping], us[k, stepping], dts[k, stepping], extra[k, stepping])
        wants = [references[v].step(ys[k + 1, v], us[k, v], dts[k, v], extra[k, v]) for v in stepping]
        assert result.excited.tolist() == [w.excited.tolist() for w in wants]
        assert result.frozen.tolist() == [w.frozen for w in wants] and not result.reset.any()
        frozen += sum(w.frozen for w in wants)
        partly += sum(w.excited.any() and not w.excited.all() for w in wants)
        refs = [references[v] for v in stepping]
        for name, ours, theirs in [
            ("innovation", result.innovation, [w.innovation for w in wants]),
            ("x", bank.x[stepped], [r.x for r in refs]),
            ("theta", bank.theta[stepped], [r.theta for r in refs]),
            ("P", bank.P[stepped], [r.P for r in refs]),
            ("S", bank.S(stepped), [r.S for r in refs]),
            ("Upsilon", bank.Ups[stepped], [r.Upsilon for r in refs]),
            ("Q", bank.Q[stepped], [r.Q for r in refs]),
            ("R", bank.R[stepped], [r.R for r in refs]),
            ("excitation", bank.excitation[stepped], [r.excitation for r in refs]),
        ]:
            np.testing.assert_allclose(ours, np.array(theirs), rtol=1e-9, atol=1e-12, err_msg=f"{name}, step {k}")
    if config.guard:  # the run reached the guard's cases, not only the paper's lines
        assert frozen > 0 and partly > 0


@pytest.mark.parametrize("model_name", sorted(MODELS))
def test_the_printed_program_is_the_one_the_bank_runs(model_name):
    model, config = MODELS[model_name](), AekfConfig()
    bank = AekfBank(model, config, capacity=1)
    slot = bank.add([1.0, 2.0, 1.5, 0.3])
    bank.theta[slot] = [0.1, 0.2]
    args = bank._buf[bank._in_rows, slot].tolist() + [1.2, 2.1, 1.4, 0.32] + [0.0, 0.0, 0.0, 0.5] + [0.4, 0.1] + [0.2]
    namespace = {"__builtins__": {"abs": abs}, **vars(SCALAR)}
    exec(program_source(model, config), namespace)  # noqa: S102 - the printed program under test
    printed = namespace[f"aekf_{model_name}"](*args)
    ran = bank.program.scalar(*args)
    assert list(printed) == list(bank.program.outputs)
    for name, where in bank.program.outputs.items():
        assert printed[name] == (list(ran[where]) if isinstance(where, slice) else ran[where])


@pytest.mark.parametrize("config", [AekfConfig(), AekfConfig(ordering="paper", adapt=1.0), AekfConfig(guard=False)])
def test_batched_equals_one_vessel_at_a_time(config):
    rng = np.random.default_rng(11)
    vessels, steps = 9, 120
    ys, us, dts = random_run(rng, steps, vessels)
    us[40:60, ::2] = 0.0  # some vessels pause: the guard freezes them, not the others
    batch = AekfBank(MODEL, config, capacity=2)  # grows while vessels join
    slots = [batch.add(ys[0, v]) for v in range(vessels)]
    singles = [AekfBank(MODEL, config, capacity=1) for _ in range(vessels)]
    for single, v in zip(singles, range(vessels)):
        single.add(ys[0, v])
    for k in range(steps):
        stepping = np.flatnonzero(rng.random(vessels) < 0.7)  # not every vessel has a fix each time
        batch.step(np.array(slots)[stepping], ys[k + 1, stepping], us[k, stepping], dts[k, stepping])
        for v in stepping:
            singles[v].step([0], ys[k + 1, v : v + 1], us[k, v : v + 1], dts[k, v : v + 1])
    for v in range(vessels):
        for name in ("x", "P", "theta", "J", "Ups", "Q", "R", "excitation"):
            np.testing.assert_allclose(getattr(batch, name)[slots[v]], getattr(singles[v], name)[0], rtol=0, atol=1e-12)


def test_join_leave_and_reset_leave_the_other_vessels_alone():
    rng = np.random.default_rng(2)
    ys, us, dts = random_run(rng, 60, 3)
    plain, busy = AekfBank(MODEL, capacity=3), AekfBank(MODEL, capacity=3)
    keep = [plain.add(ys[0, v]) for v in range(2)]
    kept = [busy.add(ys[0, v]) for v in range(2)]
    other = busy.add(ys[0, 2])
    for k in range(60):
        if k == 20:
            busy.reset(other, ys[k, 2])
        if k == 30:
            busy.remove(other)
        if k == 40:
            other = busy.add(ys[k, 2])  # rejoins into the freed slot
        live = kept + ([other] if busy.active[other] else [])
        busy.step(live, ys[k + 1, : len(live)], us[k, : len(live)], dts[k, : len(live)])
        plain.step(keep, ys[k + 1, :2], us[k, :2], dts[k, :2])
    np.testing.assert_array_equal(busy.theta[kept], plain.theta[keep])
    np.testing.assert_array_equal(busy.P[kept], plain.P[keep])


def test_no_excitation_freezes_theta_and_s():
    bank = AekfBank(MODEL, AekfConfig(), capacity=1)
    slot = bank.add([0.0, 0.0, 1.0, 0.0])
    bank.theta[slot] = [0.2, 0.1]
    J_before, theta_before = bank.J[slot].copy(), bank.theta[slot].copy()
    for k in range(200):
        result = bank.step([slot], [[(k + 1) * 0.1, 0.0, 1.0, 0.0]], [[0.0, 0.0]], [0.1])
        assert result.frozen[0] and not result.excited[0].any()
    np.testing.assert_array_equal(bank.theta[slot], theta_before)
    np.testing.assert_array_equal(bank.J[slot], J_before)


def test_without_the_guard_s_winds_up_as_lambda_to_the_minus_k():
    config = AekfConfig(guard=False, adapt=1.0)
    bank = AekfBank(MODEL, config, capacity=1)
    slot = bank.add([0.0, 0.0, 1.0, 0.0])
    for k in range(100):
        bank.step([slot], [[(k + 1) * 0.1, 0.0, 1.0, 0.0]], [[0.0, 0.0]], [0.1])
    np.testing.assert_allclose(np.diag(bank.S(slot)[0]), config.s0 * config.lam**-100, rtol=1e-9)


def test_forgetting_spares_a_direction_the_input_does_not_excite():
    bank = AekfBank(MODEL, AekfConfig(excitation_min=1e-3), capacity=1)
    slot = bank.add([0.0, 0.0, 1.0, 0.0])
    J_rr = bank.J[slot, 1, 1]
    for k in range(300):  # accelerate only: theta_r sees nothing
        result = bank.step([slot], [[0.1 * (k + 1), 0.0, 1.0 + 0.01 * k, 0.0]], [[1.0, 0.0]], [0.1])
        assert result.excited[0].tolist() == [True, False]
    assert bank.J[slot, 1, 1] == pytest.approx(J_rr, rel=1e-6)  # no lambda^-k wind-up of S_rr
    assert bank.J[slot, 0, 0] > 10 * J_rr  # theta_a gathered information


def test_forgetting_spares_a_combination_the_motion_does_not_show():
    # A crawl with the course held (no measurement): equal thrusts show the sum of the losses,
    # each diagonal entry of the information looks large, but port minus starboard is barely
    # seen. Judged by eigen-directions it is not forgotten; forgetting it (as a per-diagonal
    # rule would, and as no guard does) lets S wind up along it.
    sum_, diff = np.array([1.0, 1.0]) / np.sqrt(2.0), np.array([1.0, -1.0]) / np.sqrt(2.0)
    banks = {}
    for guard in (True, False):
        bank = AekfBank(OtterModel(), replace(TUNING["otter"], guard=guard), capacity=1)
        slot = bank.add([0.0, 0.0, 0.1, 0.0])
        start = diff @ bank.J[slot] @ diff
        for k in range(300):
            bank.step([slot], [[0.02 * (k + 1), 0.0, 0.1, 0.0]], [[3.9, 3.9]], [0.2], [[0.0, 0.0, 0.0, 1e4]])
        banks[guard] = bank
        assert sum_ @ bank.J[slot] @ sum_ > 5.0 * start  # the sum was seen, on both diagonals
    assert diff @ banks[True].J[0] @ diff >= start  # kept (and a little learned)
    assert diff @ banks[False].J[0] @ diff < 0.5 * start  # forgotten without the guard
    assert (banks[True].theta_std(0) < 0.7 * banks[False].theta_std(0)).all()


def test_course_innovation_is_wrapped():
    bank = AekfBank(MODEL, AekfConfig(), capacity=1)
    slot = bank.add([0.0, 0.0, 1.0, np.radians(179.0)])
    result = bank.step([slot], [[0.0, 0.0, 1.0, np.radians(-179.0)]], [[0.0, 0.0]], [1e-3])
    assert result.innovation[0, 3] == pytest.approx(np.radians(2.0), abs=1e-6)
    assert -np.pi < bank.x[slot, 3] <= np.pi


def test_a_non_finite_step_resets_that_vessel_only():
    bank = AekfBank(MODEL, AekfConfig(), capacity=2)
    good, bad = bank.add([0, 0, 1, 0]), bank.add([0, 0, 1, 0])
    bank.theta[bad] = [0.3, 0.3]
    result = bank.step([good, bad], [[0.1, 0, 1, 0], [np.nan, 0, 1, 0]], [[0.1, 0], [0.1, 0]], [0.1, 0.1])
    assert result.reset.tolist() == [False, True]
    assert np.isfinite(bank._buf).all()
    np.testing.assert_array_equal(bank.theta[bad], [0.0, 0.0])
    assert bank.x[good, 0] > 0.0


def test_a_singular_innovation_covariance_resets_instead_of_raising():
    bank = AekfBank(MODEL, AekfConfig(adapt=1.0), capacity=2)
    good, bad = bank.add([0, 0, 1, 0]), bank.add([0, 0, 1, 0])
    bank.P[bad] = 0.0
    bank.Q[bad] = 0.0
    bank.R[bad] = 0.0  # Sig = 0: np.linalg.solve raises for the whole batch
    result = bank.step([good, bad], [[0.1, 0, 1, 0], [0.1, 0, 1, 0]], [[0.1, 0], [0.1, 0]], [0.1, 0.1])
    assert result.reset.tolist() == [False, True]
    np.testing.assert_array_equal(bank.R[bad], np.eye(4) * 0.04)


def test_stronger_inputs_give_more_excitation_and_less_uncertainty():
    bank = AekfBank(MODEL, AekfConfig(), capacity=2)
    strong, weak = bank.add([0.0, 0.0, 1.0, 0.0]), bank.add([0.0, 0.0, 1.0, 0.0])
    for k in range(2000):  # a few forgetting windows: both reach their equilibrium
        y = [0.001 * k, 0, 1.0, 0.0]
        bank.step([strong, weak], [y, y], [[2.0, 2.0], [0.5, 0.5]], [0.001, 0.001])
    assert (bank.theta_std(strong)[0] < bank.theta_std(weak)[0]).all()
    assert (bank.excitation[strong] > 4 * bank.excitation[weak]).all()  # information ~ u^2


@pytest.mark.parametrize(
    "kwargs", [{"ordering": "forward"}, {"lam": 1.0}, {"lam": 0.0}, {"adapt": 1.5}, {"excitation_min": -1.0}]
)
def test_config_rejects_nonsense(kwargs):
    with pytest.raises(ValueError):
        AekfConfig(**kwargs)


def test_covariances_must_be_positive():
    with pytest.raises(ValueError):
        AekfBank(MODEL, AekfConfig(r0=(0.04, 0.04, 0.0, 0.04)))
