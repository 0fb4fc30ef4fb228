import numpy as np
import pytest

from services.twin.models import KinematicModel, OtterModel, measurement_matrix, plant_step
from services.twin.otter_params import OtterParams

MODEL = KinematicModel()
NO_HULL = np.zeros((1, 0))


def test_kinematic_transition_is_eqs_9_to_13():
    x = np.array([[10.0, -4.0, 2.0, 0.7]])
    dt = np.array([0.25])
    fx, _, B = MODEL.transition(x, dt, NO_HULL)
    np.testing.assert_allclose(fx[0], [10.0 + 0.25 * 2.0 * np.cos(0.7), -4.0 + 0.25 * 2.0 * np.sin(0.7), 2.0, 0.7])
    np.testing.assert_array_equal(B[0], 0.25 * np.array([[0, 0], [0, 0], [1, 0], [0, 1]]))
    np.testing.assert_array_equal(measurement_matrix(MODEL), np.eye(4))


@pytest.mark.parametrize("model", [KinematicModel(), OtterModel()], ids=lambda m: m.name)
def test_jacobian_matches_finite_differences(model):
    rng = np.random.default_rng(0)
    n = len(model.state_names)
    x = rng.normal(size=(6, n)) * ([10, 10, 2, 3, 0.3][:n])
    dt = rng.uniform(0.01, 1.0, 6)
    hull = np.tile(model.default_params, (6, 1))
    _, F, _ = model.transition(x, dt, hull)
    h = 1e-6
    for j in range(n):
        step = np.zeros(n)
        step[j] = h
        numeric = (model.transition(x + step, dt, hull)[0] - model.transition(x - step, dt, hull)[0]) / (2 * h)
        np.testing.assert_allclose(F[:, :, j], numeric, atol=1e-7)


def test_otter_model_rows_are_the_surge_and_yaw_equations():
    model, p = OtterModel(), OtterParams()
    x = np.array([[0.0, 0.0, 1.2, 0.1, 0.05]])
    dt = np.array([0.2])
    u = np.array([[60.0, 40.0]])
    out = plant_step(model, x, u, np.zeros((1, 2)), dt)[0]
    assert out[2] == pytest.approx(1.2 + 0.2 * (100.0 - p.d_u_nspm * 1.2) / p.m11_kg)
    yaw = p.lever_m * 20.0 - p.d_r_nms * 0.05 - p.d_rr_nms2 * 0.05 * 0.05
    assert out[4] == pytest.approx(0.05 + 0.2 * yaw / p.m33_kgm2)
    assert out[3] == pytest.approx(0.1 + 0.2 * 0.05)
    # more port thrust turns the bow to starboard; a dead port propeller gives no moment from it
    dead = plant_step(model, x, u, np.array([[1.0, 0.0]]), dt)[0]
    assert dead[4] < x[0, 4] < out[4]


def test_a_total_loss_cancels_the_input():
    x = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    u = np.array([[2.0, 0.5], [2.0, 0.5]])
    theta = np.array([[1.0, 1.0], [0.5, 0.0]])
    out = plant_step(MODEL, x, u, theta, np.array([0.1, 0.1]))
    np.testing.assert_allclose(out[0, 2:], [1.0, 0.0])
    np.testing.assert_allclose(out[1, 2:], [1.0 + 0.1 * 0.5 * 2.0, 0.1 * 0.5])
