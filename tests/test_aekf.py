"""The batched AEKF against the paper's equations, against itself one vessel at a time, and
under bad input."""

import numpy as np
import pytest

from services.twin.aekf import AekfBank, AekfConfig
from services.twin.models import KinematicModel, measurement_matrix

MODEL = KinematicModel()


def paper_reference(config: AekfConfig, ys, us, dts):
    """DESIGN 3.4 written out literally for one vessel (covariance form, explicit inverses, no
    guard): the yardstick the information-form bank is held against."""
    C = measurement_matrix(MODEL)
    n, p = 4, 2
    x = np.zeros(n)
    x[:4] = ys[0]
    P, Q, R = np.eye(n) * config.p0, np.eye(n) * config.q0, np.eye(4) * config.r0
    S, Ups, theta = np.eye(p) * config.s0, np.zeros((n, p)), np.zeros(p)
    lam, a = config.lam, config.adapt
    thetas, xs = [], []
    for y, u, dt in zip(ys[1:], us, dts):
        fx, F, B = (arr[0] for arr in MODEL.transition(x[None], np.array([dt]), np.zeros((1, 0))))
        Phi = -B @ np.diag(u)
        Pm = F @ P @ F.T + Q
        Sig = C @ Pm @ C.T + R
        K = Pm @ C.T @ np.linalg.inv(Sig)
        P = (np.eye(n) - K @ C) @ Pm
        Om = C @ (F @ Ups + Phi)
        Ups = (np.eye(n) - K @ C) @ (F @ Ups + Phi)
        Lam = np.linalg.inv(lam * Sig + Om @ S @ Om.T)
        G = S @ Om.T @ Lam
        S = (S - S @ Om.T @ Lam @ Om @ S) / lam
        if config.ordering == "predictive":
            xbar = fx + B @ u + Phi @ theta
            ytil = y - C @ xbar
            theta_new = theta + G @ ytil
            x = xbar + K @ ytil + Ups @ (theta_new - theta)
        else:
            ytil = y - C @ x
            theta_new = theta + G @ ytil
            x = fx + B @ u + Phi @ theta_new + K @ ytil + Ups @ G @ ytil
        theta = theta_new
        Q = a * Q + (1 - a) * np.outer(K @ ytil, K @ ytil)
        R = a * R + (1 - a) * (np.outer(ytil, ytil) + C @ Pm @ C.T)
        thetas.append(theta.copy())
        xs.append(x.copy())
    return np.array(thetas), np.array(xs)


def random_run(rng, steps, vessels=1):
    """Measurements that wander like a slow boat (course kept inside (-pi, pi), so the literal
    reference needs no wrapping) with random inputs and dt."""
    ys = np.empty((steps + 1, vessels, 4))
    ys[0] = rng.normal(0.0, 1.0, (vessels, 4)) * [5, 5, 0.3, 0.3] + [0, 0, 1.5, 0]
    for k in range(steps):
        ys[k + 1] = ys[k] + rng.normal(0.0, 1.0, (vessels, 4)) * [0.3, 0.3, 0.05, 0.02]
    us = rng.normal(0.0, 1.0, (steps, vessels, 2)) * [0.5, 0.2]
    dts = rng.uniform(0.05, 0.5, (steps, vessels))
    return ys, us, dts


@pytest.mark.parametrize("ordering", ["predictive", "paper"])
@pytest.mark.parametrize("adapt", [0.999, 1.0])
def test_bank_follows_the_papers_equations(ordering, adapt):
    config = AekfConfig(ordering=ordering, adapt=adapt, guard=False)
    ys, us, dts = random_run(np.random.default_rng(4), 300)
    ref_theta, ref_x = paper_reference(config, ys[:, 0], us[:, 0], dts[:, 0])
    bank = AekfBank(MODEL, config, capacity=1)
    slot = bank.add(ys[0, 0])
    for k in range(300):
        bank.step([slot], ys[k + 1], us[k], dts[k])
        np.testing.assert_allclose(bank.theta[slot], ref_theta[k], rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(bank.x[slot], ref_x[k], rtol=1e-9, atol=1e-9)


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
