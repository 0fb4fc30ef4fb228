import numpy as np

from services.twin.models import KinematicModel, measurement_matrix, plant_step

MODEL = KinematicModel()


def test_kinematic_transition_is_eqs_9_to_13():
    x = np.array([[10.0, -4.0, 2.0, 0.7]])
    dt = np.array([0.25])
    fx, _, B = MODEL.transition(x, dt)
    np.testing.assert_allclose(fx[0], [10.0 + 0.25 * 2.0 * np.cos(0.7), -4.0 + 0.25 * 2.0 * np.sin(0.7), 2.0, 0.7])
    np.testing.assert_array_equal(B[0], 0.25 * np.array([[0, 0], [0, 0], [1, 0], [0, 1]]))
    np.testing.assert_array_equal(measurement_matrix(MODEL), np.eye(4))


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 4)) * [10, 10, 2, 3]
    dt = rng.uniform(0.01, 1.0, 5)
    _, F, _ = MODEL.transition(x, dt)
    h = 1e-6
    for j in range(4):
        step = np.zeros(4)
        step[j] = h
        numeric = (MODEL.transition(x + step, dt)[0] - MODEL.transition(x - step, dt)[0]) / (2 * h)
        np.testing.assert_allclose(F[:, :, j], numeric, atol=1e-8)


def test_a_total_loss_cancels_the_input():
    x = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    u = np.array([[2.0, 0.5], [2.0, 0.5]])
    theta = np.array([[1.0, 1.0], [0.5, 0.0]])
    out = plant_step(MODEL, x, u, theta, np.array([0.1, 0.1]))
    np.testing.assert_allclose(out[0, 2:], [1.0, 0.0])
    np.testing.assert_allclose(out[1, 2:], [1.0 + 0.1 * 0.5 * 2.0, 0.1 * 0.5])
