import numpy as np
import pytest

from services.twin.models import KinematicModel, OtterModel, measurement_matrix, plant_step
from services.twin.otter_params import OtterParams

MODEL = KinematicModel()
NO_HULL = np.zeros((1, 0))


def test_kinematic_transition_is_eqs_9_to_13():
    x = np.array([[10.0, -4.0, 2.0, 0.7]])
    dt = np.array([0.25])
    fx, _, B = MODEL.transition(x, np.array([[0.3, -0.1]]), dt, NO_HULL)
    np.testing.assert_allclose(fx[0], [10.0 + 0.25 * 2.0 * np.cos(0.7), -4.0 + 0.25 * 2.0 * np.sin(0.7), 2.0, 0.7])
    np.testing.assert_array_equal(B[0], 0.25 * np.array([[0, 0], [0, 0], [1, 0], [0, 1]]))
    np.testing.assert_array_equal(measurement_matrix(MODEL), np.eye(4))


@pytest.mark.parametrize("model", [KinematicModel(), OtterModel()], ids=lambda m: m.name)
def test_jacobian_of_the_whole_transition_matches_finite_differences(model):
    # F is the Jacobian of f(x) + B(x) u: the otter's B depends on the yaw rate (its impulse
    # passes through the damping step), so F_rr misses a few per cent at 5 Hz without it
    rng = np.random.default_rng(0)
    n, p = len(model.state_names), len(model.theta_names)
    x = rng.normal(size=(6, n)) * ([10, 10, 2, 3, 0.3][:n])
    u = rng.normal(size=(6, p)) * (40.0 if model.name == "otter" else 0.5)
    dt = rng.uniform(0.01, 1.0, 6)
    # the surge row's quadratic drag, and the yaw damping that grows with the speed, too
    learned = OtterParams(d_uu_ns2pm2=20.0, surge_bias_n=-6.0, d_ruu_ns3pm=-40.0)
    hull = np.tile(model.params_row(learned) if model.name == "otter" else model.default_params, (6, 1))
    _, F, _ = model.transition(x, u, dt, hull)

    def moved(x):
        fx, _, B = model.transition(x, u, dt, hull)
        return fx + np.einsum("vij,vj->vi", B, u)

    h = 1e-6
    for j in range(n):
        step = np.zeros(n)
        step[j] = h
        np.testing.assert_allclose(F[:, :, j], (moved(x + step) - moved(x - step)) / (2 * h), atol=1e-7)


def test_the_yaw_damping_makes_b_depend_on_the_rate():  # the case the whole Jacobian is for
    model = OtterModel()
    x, u, dt = np.array([[0.0, 0.0, 1.5, 0.0, 0.3]]), np.array([[80.0, 20.0]]), np.array([0.2])
    hull = model.default_params[None]
    _, F, B = model.transition(x, u, dt, hull)
    _, F0, _ = model.transition(x, np.zeros((1, 2)), dt, hull)
    assert F[0, 4, 4] != pytest.approx(F0[0, 4, 4], rel=0.01)  # the moment's term is not negligible


def test_otter_model_small_steps_follow_the_surge_and_yaw_equations():
    model, p = OtterModel(), OtterParams(d_uu_ns2pm2=20.0, surge_bias_n=3.0)
    x = np.array([[0.0, 0.0, 1.2, 0.1, 0.05]])
    dt = np.array([1e-3])
    u = np.array([[60.0, 40.0]])
    out = plant_step(model, x, u, np.zeros((1, 2)), dt, model.params_row(p)[None])[0]
    surge = 100.0 + p.surge_bias_n - p.d_u_nspm * 1.2 - p.d_uu_ns2pm2 * 1.2 * 1.2
    assert (out[2] - 1.2) / 1e-3 == pytest.approx(surge / p.m11_kg, rel=1e-3)
    yaw = p.lever_m * 20.0 - p.d_r_nms * 0.05 - p.d_rr_nms2 * 0.05 * 0.05
    assert (out[4] - 0.05) / 1e-3 == pytest.approx(yaw / p.m33_kgm2, rel=1e-3)
    assert out[3] == pytest.approx(0.1 + 1e-3 * 0.05)
    # more port thrust turns the bow to starboard; a dead port propeller gives no moment from it
    dead = plant_step(model, x, u, np.array([[1.0, 0.0]]), dt)[0]
    assert dead[4] < x[0, 4] < out[4]


def test_otter_discretisation_is_stable_at_any_rate_and_step():
    model = OtterModel()
    x = np.array([[0.0, 0.0, 1.5, 0.0, 2.0], [0.0, 0.0, 1.5, 0.0, -2.0]])  # spinning hard
    for dt in (0.2, 1.0, 5.0):
        out = plant_step(model, x, np.zeros((2, 2)), np.zeros((2, 2)), np.full(2, dt))
        assert np.all(np.abs(out[:, 4]) < 2.0) and np.all(np.sign(out[:, 4]) == np.sign(x[:, 4]))
        assert np.all((0.0 < out[:, 2]) & (out[:, 2] < 1.5))


def test_otter_damping_matches_the_ode_it_solves():
    model, p = OtterModel(), OtterParams()
    r0, dt = 0.4, 1.0
    out = plant_step(model, np.array([[0, 0, 1.0, 0, r0]]), np.zeros((1, 2)), np.zeros((1, 2)), np.array([dt]))[0]
    r, h = r0, 1e-5  # fine Euler on r' = -(d_r + d_rr |r|) r / m33 and U' = -d_u U / m11
    u = 1.0
    for _ in range(int(dt / h)):
        r -= h * (p.d_r_nms + p.d_rr_nms2 * abs(r)) * r / p.m33_kgm2
        u -= h * p.d_u_nspm * u / p.m11_kg
    assert out[4] == pytest.approx(r, rel=1e-4) and out[2] == pytest.approx(u, rel=1e-4)


@pytest.mark.parametrize("dt", [0.2, 1.0])
def test_a_steady_turn_settles_at_the_continuous_equilibrium(dt):
    # l dT = d_r r + d_rr |r| r at equilibrium; the discrete model must not overstate it
    model, p = OtterModel(), OtterParams()
    diff = 4.0  # N of thrust difference
    a, b, c = p.d_rr_nms2, p.d_r_nms, -p.lever_m * diff
    r_eq = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
    x = np.array([[0.0, 0.0, 1.5, 0.0, 0.0]])
    for _ in range(int(120 / dt)):
        x = plant_step(model, x, np.array([[60.0 + diff / 2, 60.0 - diff / 2]]), np.zeros((1, 2)), np.array([dt]))
    assert x[0, 4] == pytest.approx(r_eq, rel=0.03 if dt <= 0.2 else 0.2)  # measured: 1 %, 16 %


@pytest.mark.parametrize("dt_s", [0.2, 1.0])
def test_the_surge_equilibrium_with_quadratic_drag_is_exact_at_any_rate(dt_s):
    # thrust held, the discrete surge settles where d_u U + d_uu U^2 = T + b, at 5 Hz and 1 Hz
    model, p = OtterModel(), OtterParams(d_uu_ns2pm2=25.0, surge_bias_n=-4.0)
    x, u = np.array([[0.0, 0.0, 0.3, 0.0, 0.0]]), np.array([[70.0, 70.0]])
    for _ in range(200):
        x = plant_step(model, x, u, np.zeros((1, 2)), np.array([dt_s]), model.params_row(p)[None])
    speed = x[0, 2]
    assert p.d_u_nspm * speed + p.d_uu_ns2pm2 * speed * speed == pytest.approx(140.0 + p.surge_bias_n, rel=1e-9)
