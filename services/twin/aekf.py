"""Adaptive extended Kalman filter for loss-of-effectiveness faults (paper eqs 14-26, Zhang 2018).

One ``AekfBank`` steps many vessels at once as stacked arrays: x (V, n), P (V, n, n),
theta (V, p), S (V, p, p), Upsilon (V, n, p). A step takes the vessels that have a new
measurement, each with its own dt and input. The process model is
    x+ = f(x) + B (I - diag theta) u = f(x) + B u + Phi theta,   Phi = -B diag(u),
and the recursion, in the paper's symbols (DESIGN 3.4):
    F   = df/dx at xhat
    Pm  = F P F' + Q                  Sig = C Pm C' + R            K = Pm C' Sig^-1
    P   = (I - K C) Pm
    Ups = (I - K C)(F Ups_old + Phi)  Om  = C (F Ups_old + Phi)
    Lam = (lambda Sig + Om S Om')^-1  G   = S Om' Lam              S = (S - S Om' Lam Om S) / lambda
Orderings: ``predictive`` (Zhang) innovates against the prediction xbar = f(xhat) + B u + Phi theta;
``paper`` (the authors' code) innovates against the last xhat and predicts afterwards.

The bank carries the information matrix J = S^-1 instead of S: by the matrix inversion lemma
the last line is J = lambda J + Om' Sig^-1 Om and G = S Om' Sig^-1, which needs one p x p
inverse a step and no m x m one beyond Sig's.

Guards the paper lacks: inverses are solves; P and J are symmetrised; course innovations are
wrapped into (-pi, pi]; forgetting (the lambda) acts only on the theta directions this step
excites, and theta and S are frozen when no direction is excited (without this S grows as
lambda^-k through a pause and the next input step throws theta wild); a step that would put a
NaN or inf into the state resets that vessel instead of raising.
"""

from dataclasses import dataclass
from typing import Literal

import numpy as np

from services.twin.inputs import wrap_pi
from services.twin.models import Model

Ordering = Literal["predictive", "paper"]


def _diag(value, size: int) -> np.ndarray:
    """A diagonal matrix from a scalar or a per-component sequence."""
    diag = np.broadcast_to(np.asarray(value, dtype=float), (size,))
    if not (np.all(np.isfinite(diag)) and np.all(diag > 0.0)):
        raise ValueError(f"covariance diagonals must be finite and > 0, got {value}")
    return np.diag(diag)


@dataclass(frozen=True, slots=True)
class AekfConfig:
    """Tuning. Defaults are the paper's reference tuning (DESIGN 3.4)."""

    ordering: Ordering = "predictive"
    p0: float | tuple[float, ...] = 1.0
    q0: float | tuple[float, ...] = 0.01
    r0: float | tuple[float, ...] = 0.04
    s0: float | tuple[float, ...] = 0.1
    lam: float = 0.995  # forgetting factor lambda in (0, 1)
    adapt: float = 0.999  # online noise adaptation a; 1 turns it off
    guard: bool = True  # the excitation guard
    # A theta direction counts as excited when the information this step carries about it,
    # diag(Om' Sig^-1 Om) / (1 - lambda) (the S^-1 it would hold S at if kept up), is above this.
    # It scales with dt^2 / R: pick it per model and rate.
    excitation_min: float = 1e-3

    def __post_init__(self) -> None:
        if self.ordering not in ("predictive", "paper"):
            raise ValueError(f"ordering must be 'predictive' or 'paper', got {self.ordering!r}")
        if not 0.0 < self.lam < 1.0:
            raise ValueError(f"lam must be in (0, 1), got {self.lam}")
        if not 0.0 < self.adapt <= 1.0:
            raise ValueError(f"adapt must be in (0, 1], got {self.adapt}")
        if not self.excitation_min >= 0.0:
            raise ValueError(f"excitation_min must be >= 0, got {self.excitation_min}")


@dataclass(frozen=True, slots=True)
class StepResult:
    """Per stepped vessel, in the order of the ``slots`` given to ``step``."""

    excited: np.ndarray  # (k, p) bool: theta directions this step could see
    frozen: np.ndarray  # (k,) bool: theta and S were held (no direction excited)
    reset: np.ndarray  # (k,) bool: the step went non-finite and the vessel was reset
    innovation: np.ndarray  # (k, m): y - C xbar (predictive) or y - C xhat (paper), wrapped


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched a^-1 b; a vessel whose matrix is singular gets NaN (and is reset) instead of
    failing the whole batch."""
    try:
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        out = np.full(b.shape, np.nan)
        for i in range(len(out)):
            try:
                out[i] = np.linalg.solve(a[i], b[i])
            except np.linalg.LinAlgError:
                pass
        return out


_FLIP_SIGNS = np.array([[1.0, -1.0], [-1.0, 1.0]])


def _inv_sym(a: np.ndarray) -> np.ndarray:
    """Batched inverse of the small symmetric (p x p) theta matrices; closed form for 2 x 2."""
    if a.shape[-1] != 2:
        return np.linalg.inv(a)
    det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
    return a[:, ::-1, ::-1] * _FLIP_SIGNS / det[:, None, None]  # adj(a) / det(a), a symmetric


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + a.transpose(0, 2, 1))


class AekfBank:
    """The AEKF of many vessels. Vessels live in slots; ``add``/``remove``/``reset`` touch one
    slot only, so a vessel can join, leave or restart without disturbing the others.

    Each slot is one row of a buffer holding all of that vessel's filter arrays and its hull
    (model parameters), so a step gathers and scatters its vessels once; ``x``, ``P``,
    ``theta``, ``J``, ``Ups``, ``Q``, ``R``, ``excitation`` and ``hull`` are views into it,
    shaped (capacity, ...).
    """

    def __init__(self, model: Model, config: AekfConfig = AekfConfig(), capacity: int = 8) -> None:
        self.model = model
        self.config = config
        n, p, m = len(model.state_names), len(model.theta_names), model.n_measured
        self.n, self.p, self.m = n, p, m
        layout = {
            "x": (n,), "P": (n, n), "theta": (p,), "J": (p, p),
            "Ups": (n, p), "Q": (n, n), "R": (m, m), "excitation": (p,),
            "hull": (len(model.param_names),),
        }  # fmt: skip
        sizes = [int(np.prod(shape)) for shape in layout.values()]
        starts = np.cumsum([0] + sizes)
        self._fields = [(name, slice(a, b), shape) for (name, shape), a, b in zip(layout.items(), starts, starts[1:])]
        self._p0, self._q0 = _diag(config.p0, n), _diag(config.q0, n)
        self._r0, self._j0 = _diag(config.r0, m), np.linalg.inv(_diag(config.s0, p))
        self._angle_outputs = np.flatnonzero(model.angle_states[:m])
        self._angle_states = np.flatnonzero(model.angle_states)
        self._buf = np.zeros((max(1, capacity), int(starts[-1])))
        self.active = np.zeros(len(self._buf), dtype=bool)
        self._bind(self._buf, self)

    def _bind(self, block: np.ndarray, target) -> None:
        """Set ``target.<name>`` to views of ``block`` (rows = vessels) for every array."""
        rows = len(block)
        for name, columns, shape in self._fields:
            setattr(target, name, block[:, columns].reshape((rows, *shape)))

    # --- slots -------------------------------------------------------------------------
    def add(self, y0: np.ndarray, theta0: np.ndarray | None = None, hull: np.ndarray | None = None) -> int:
        """Start a vessel at its first measurement (xhat0 = y0 on the measured states), with its
        own model parameters (``hull``, the model's defaults when None)."""
        free = np.flatnonzero(~self.active)
        if len(free) == 0:
            self._buf = np.concatenate([self._buf, np.zeros_like(self._buf)])
            self.active = np.concatenate([self.active, np.zeros_like(self.active)])
            self._bind(self._buf, self)
            free = np.flatnonzero(~self.active)
        slot = int(free[0])
        self.active[slot] = True
        self.reset(slot, y0, theta0)
        self.hull[slot] = self.model.default_params if hull is None else hull
        return slot

    def remove(self, slot: int) -> None:
        self.active[slot] = False

    def reset(self, slot: int, y0: np.ndarray, theta0: np.ndarray | None = None) -> None:
        """Restart one vessel from a measurement; ``theta0`` warm-starts the fault estimate.
        The vessel keeps its hull."""
        hull = self.hull[slot].copy()
        self._buf[slot] = 0.0
        self.hull[slot] = hull
        self.restart_state(slot, y0)
        self.theta[slot] = 0.0 if theta0 is None else theta0
        self.J[slot] = self._j0
        self.Q[slot] = self._q0
        self.R[slot] = self._r0

    def restart_state(self, slot: int, y0: np.ndarray) -> None:
        """Re-initialise the state (x, P, Ups) from a measurement, keeping what the filter has
        learned about the faults (theta, S, the adapted Q and R): after a long gap the motion
        is unknown, the propellers are not."""
        self.x[slot] = 0.0
        self.x[slot, : self.m] = np.nan_to_num(np.asarray(y0, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)
        self.P[slot] = self._p0
        self.Ups[slot] = 0.0

    def S(self, slots) -> np.ndarray:
        """The paper's S = J^-1 for the given slots, (k, p, p)."""
        return _inv_sym(self.J[np.atleast_1d(slots)])

    def theta_std(self, slots) -> np.ndarray:
        """1-sigma of theta: with forgetting, Cov(theta) ~ S / (1 + lambda) at equilibrium."""
        return np.sqrt(np.diagonal(self.S(slots), axis1=1, axis2=2) / (1.0 + self.config.lam))

    # --- the recursion ------------------------------------------------------------------
    def step(self, slots, y: np.ndarray, u: np.ndarray, dt_s: np.ndarray) -> StepResult:
        """One AEKF step for the vessels in ``slots`` with measurements y (k, m), inputs u (k, p)
        and time since their last step dt (k,)."""
        cfg, n, m, p = self.config, self.n, self.m, self.p
        slots = np.asarray(slots, dtype=np.intp)
        k = len(slots)
        y = np.asarray(y, dtype=float).reshape(k, m)
        u = np.asarray(u, dtype=float).reshape(k, p, 1)
        dt = np.asarray(dt_s, dtype=float).reshape(k)
        v = _Rows()
        self._bind(self._buf[slots], v)

        fx, F, B = self.model.transition(v.x, dt, v.hull)
        Phi = -B * u.reshape(k, 1, p)  # -B diag(u)
        Pm = F @ v.P @ F.transpose(0, 2, 1) + v.Q  # eq 17
        CPm = Pm[:, :m, :]  # C = [I_m 0]: the measured states come first
        Sig = CPm[:, :, :m] + v.R  # eq 18: C Pm C' + R
        FUPhi = F @ v.Ups + Phi
        Om = FUPhi[:, :m, :]  # eq 22: Om = C (F Ups_old + Phi)
        # One solve gives Sig^-1 C Pm = K' (eq 19, Sig symmetric) and Sig^-1 Om.
        sol = _solve(Sig, np.concatenate((CPm, Om), axis=2))
        K = sol[:, :, :n].transpose(0, 2, 1)
        SigInvOm = sol[:, :, n:]
        P_new = _sym(Pm - K @ CPm)  # eq 20: (I - K C) Pm
        Ups = FUPhi - K @ Om  # eq 21: (I - K C)(F Ups_old + Phi)

        # The information about theta this step carries, Om' Sig^-1 Om; its diagonal over
        # (1 - lambda) is the excitation of each direction (the S^-1 it would hold if kept up).
        info = Om.transpose(0, 2, 1) @ SigInvOm
        level = np.diagonal(info, axis1=1, axis2=2) / (1.0 - cfg.lam)
        excited = level >= cfg.excitation_min if cfg.guard else np.ones(level.shape, dtype=bool)
        frozen = ~excited.any(axis=1)

        # Eqs 23-25 in information form: J = D J D + Om' Sig^-1 Om, S = J^-1, G = S Om' Sig^-1,
        # with D = diag(lambda^1/2) on the directions this step excites and 1 elsewhere. When
        # every direction is excited this is exactly the paper's Lam, G and S; D = 1 keeps an
        # unexcited direction from winding up as lambda^-k.
        d = np.where(excited, np.sqrt(cfg.lam), 1.0)
        J_new = _sym(d[:, :, None] * v.J * d[:, None, :] + info)
        G = _inv_sym(J_new) @ SigInvOm.transpose(0, 2, 1)
        if frozen.any():
            G[frozen] = 0.0
            J_new[frozen] = v.J[frozen]

        x_pred = fx + (B @ u)[:, :, 0]  # f(xhat) + B u
        theta = v.theta
        if cfg.ordering == "predictive":
            xbar = x_pred + (Phi @ theta[:, :, None])[:, :, 0]
            ytil = self._innovation(y, xbar[:, :m])
            dtheta = G @ ytil[:, :, None]
            theta_new = theta + dtheta[:, :, 0]  # eq 26
            x_new = xbar + (K @ ytil[:, :, None] + Ups @ dtheta)[:, :, 0]
        else:
            ytil = self._innovation(y, v.x[:, :m])
            dtheta = G @ ytil[:, :, None]
            theta_new = theta + dtheta[:, :, 0]
            x_new = x_pred + (Phi @ theta_new[:, :, None] + K @ ytil[:, :, None] + Ups @ dtheta)[:, :, 0]
        x_new[:, self._angle_states] = wrap_pi(x_new[:, self._angle_states])

        Q, R = v.Q, v.R
        if cfg.adapt < 1.0:  # the authors' online noise adaptation, after K and Sig are formed
            a = cfg.adapt
            Kytil = K @ ytil[:, :, None]
            Q = a * Q + (1.0 - a) * (Kytil @ Kytil.transpose(0, 2, 1))
            R = a * R + (1.0 - a) * (ytil[:, :, None] * ytil[:, None, :] + CPm[:, :, :m])
        excitation = cfg.lam * v.excitation + (1.0 - cfg.lam) * level

        parts = (x_new, P_new, theta_new, J_new, Ups, Q, R, excitation, v.hull)
        self._buf[slots] = np.concatenate([a.reshape(k, -1) for a in parts], axis=1)
        # A NaN or inf anywhere in the step reaches x or theta (K, Ups and G multiply into them,
        # and NaN * 0 is NaN), so checking those two covers every array.
        finite = np.isfinite(x_new.sum(axis=1) + theta_new.sum(axis=1))
        if not finite.all():
            for i in np.flatnonzero(~finite):
                self.reset(int(slots[i]), y[i])
        return StepResult(excited=excited, frozen=frozen, reset=~finite, innovation=ytil)

    def _innovation(self, y: np.ndarray, y_hat: np.ndarray) -> np.ndarray:
        ytil = y - y_hat
        ytil[:, self._angle_outputs] = wrap_pi(ytil[:, self._angle_outputs])
        return ytil


class _Rows:
    """Holder for the per-step views of the gathered rows (names as on the bank)."""
