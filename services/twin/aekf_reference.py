"""The AEKF as the paper writes it (Bhagavathi, Kufoalor & Hasan 2023, eqs 14-26, after Zhang
2018; DESIGN 3.4 resolves its garbled typesetting), one vessel, plain numpy: the yardstick the
fast path is held against.

Covariance form, explicit inverses, one equation a line in the paper's symbols and with its
number; nothing traced, nothing batched, nothing clever. ``services.twin.aekf`` computes the
same numbers in information form (J = S^-1, Cholesky solves) over many vessels at once, and
tests/test_aekf.py holds it to this, step for step.

Besides the paper's lines there are, each marked, what DESIGN 3.4 adds:
- the authors' code: the ``paper`` ordering and the online adaptation of Q and R (a < 1);
- guards: angles wrapped into (-pi, pi]; variance a fix adds to a measurement row (``r_extra``,
  a course held at low speed); and the excitation guard (``guard=True``): forgetting acts only
  on the eigen-directions of theta's information that this step excites, and theta and S are
  held when it excites none. With every direction excited, or ``guard=False``, eqs 21-23 are
  the paper's.
The bank's reset of a vessel whose step goes non-finite has no counterpart here.
"""

from dataclasses import dataclass

import numpy as np

from services.twin.aekf import AekfConfig, _diag, step_lambda
from services.twin.angles import wrap_pi
from services.twin.models import Model, measurement_matrix


@dataclass(frozen=True, slots=True)
class ReferenceStep:
    innovation: np.ndarray  # (m,): ytil, wrapped
    excited: np.ndarray  # (p,) bool
    frozen: bool


class AekfReference:
    """One vessel's AEKF. The estimate and the filter's matrices are attributes in the paper's
    symbols: x (xhat), P, theta, S, Upsilon, Q, R, and the excitation (a running mean of each
    direction's level, as the bank reports it)."""

    def __init__(self, model: Model, config: AekfConfig, y0, hull=None) -> None:
        n, m, p = len(model.state_names), model.n_measured, len(model.theta_names)
        self.model, self.config = model, config
        self.hull = model.default_params if hull is None else np.asarray(hull, dtype=float)
        self.C = measurement_matrix(model)
        self.x = np.zeros(n)
        self.x[:m] = y0  # xhat0: the first measurement, 0 on the unmeasured states
        self.P, self.Q, self.R = _diag(config.p0, n), _diag(config.q0, n), _diag(config.r0, m)
        self.S, self.Upsilon = _diag(config.s0, p), np.zeros((n, p))
        self.theta, self.excitation = np.zeros(p), np.zeros(p)

    def step(self, y, u, dt: float, r_extra=0.0) -> ReferenceStep:
        """One step with the measurement y (m,), the input u (p,), dt since the last step, and
        the variance this fix adds to each measurement row (``r_extra``, (m,) or a number)."""
        C, I, a = self.C, np.eye(len(self.x)), self.config.adapt  # noqa: E741 (the paper's I)
        lam = step_lambda(self.config, dt, np)  # lambda, or per lam_dt_s of time (DESIGN 3.4)
        u = np.asarray(u, dtype=float)
        # f(xhat), B of x+ = f(x) + B u_eff with u_eff = (I - diag theta) u, and F, the Jacobian
        # of that whole transition at xhat (eq 14)
        u_eff = (1.0 - self.theta) * u
        fx, F, B = (v[0] for v in self.model.transition(self.x[None], u_eff[None], np.array([dt]), self.hull[None]))
        Phi = -B @ np.diag(u)  # so that x+ = f(x) + B u + Phi theta

        Pm = F @ self.P @ F.T + self.Q  # eq 15: P(k|k-1)
        Sigma = C @ Pm @ C.T + self.R + np.diag(np.broadcast_to(r_extra, len(C)))  # eq 16 (+ the fix's extra)
        K = Pm @ C.T @ np.linalg.inv(Sigma)  # eq 17
        P = (I - K @ C) @ Pm  # eq 18
        Upsilon = (I - K @ C) @ (F @ self.Upsilon + Phi)  # eq 19
        Omega = C @ (F @ self.Upsilon + Phi)  # eq 20

        # Guard: the information this step carries about theta, over (1 - lambda) (the S^-1 it
        # would hold S at if kept up): its eigen-directions above the level are excited; a theta
        # direction is reported excited when its marginal information (the other unknown) is.
        info = Omega.T @ np.linalg.inv(Sigma) @ Omega / (1.0 - lam)
        eigenvalues, vectors = np.linalg.eigh(info)
        seen = eigenvalues >= self.config.excitation_min if self.config.guard else np.ones(len(info), bool)
        level = np.array([_marginal(info, j) for j in range(len(info))])
        excited = level >= self.config.excitation_min if self.config.guard else np.ones(len(level), bool)
        # Guard: an unexcited eigen-direction is not forgotten. Scaling S by c = lambda^1/2 D^-1
        # beforehand cancels eq 23's 1/lambda there: S becomes (D S^-1 D + Omega' Sigma^-1 Omega)^-1
        # with D = I + (lambda^1/2 - 1) Pi, Pi the projector on the excited eigen-directions, as
        # in the bank. With every direction excited, c = I and eqs 21-23 are the paper's.
        Pi = vectors[:, seen] @ vectors[:, seen].T
        c = np.sqrt(lam) * np.eye(len(info)) + (1.0 - np.sqrt(lam)) * Pi
        S = c @ self.S @ c
        Lambda = np.linalg.inv(lam * Sigma + Omega @ S @ Omega.T)  # eq 21
        G = S @ Omega.T @ Lambda  # eq 22
        S = (S - S @ Omega.T @ Lambda @ Omega @ S) / lam  # eq 23
        frozen = not seen.any()
        if frozen:  # guard: no direction excited: theta and S are held
            G, S = np.zeros_like(G), self.S

        if self.config.ordering == "predictive":  # Zhang's form
            x_bar = fx + B @ u + Phi @ self.theta  # the prediction eq 24 innovates against
            y_tilde = self._wrapped(y - C @ x_bar)  # eq 24
            theta = self.theta + G @ y_tilde  # eq 25
            x = x_bar + K @ y_tilde + Upsilon @ (theta - self.theta)  # eq 26
        else:  # the authors' code: innovate against the last xhat, predict afterwards
            y_tilde = self._wrapped(y - C @ self.x)  # eq 24
            theta = self.theta + G @ y_tilde  # eq 25
            x = fx + B @ u + Phi @ theta + K @ y_tilde + Upsilon @ G @ y_tilde  # eq 26
        x = np.where(self.model.angle_states, wrap_pi(x), x)  # guard: angles kept in (-pi, pi]

        # The authors' code adapts the noise once K and Sigma are formed (a = 1: off).
        self.Q = a * self.Q + (1.0 - a) * np.outer(K @ y_tilde, K @ y_tilde)
        self.R = a * self.R + (1.0 - a) * (np.outer(y_tilde, y_tilde) + C @ Pm @ C.T)
        self.x, self.P, self.theta, self.S, self.Upsilon = x, P, theta, S, Upsilon
        self.excitation = lam * self.excitation + (1.0 - lam) * level
        return ReferenceStep(innovation=y_tilde, excited=excited, frozen=frozen)

    def _wrapped(self, y_tilde: np.ndarray) -> np.ndarray:
        """Guard: the course innovation wrapped into (-pi, pi] before it touches K or G."""
        return np.where(self.model.angle_states[: len(y_tilde)], wrap_pi(y_tilde), y_tilde)


def _marginal(info: np.ndarray, j: int) -> float:
    """The information about direction j with the others unknown: the Schur complement of the
    rest (a pseudo-inverse where the rest carries none)."""
    rest = [i for i in range(len(info)) if i != j]
    block = info[np.ix_(rest, rest)]
    return float(info[j, j] - info[j, rest] @ np.linalg.pinv(block) @ info[rest, j])
