"""Adaptive extended Kalman filter for loss-of-effectiveness faults (paper eqs 14-26, Zhang 2018).

One ``AekfBank`` steps many vessels at once: x (V, n), P (V, n, n), theta (V, p), S (V, p, p),
Upsilon (V, n, p). A step takes the vessels that have a new measurement, each with its own dt
and input. The process model is
    x+ = f(x) + B (I - diag theta) u = f(x) + B u + Phi theta,   Phi = -B diag(u),
and the recursion, in the paper's symbols and numbering (DESIGN 3.4):
    F      = df/dx at xhat                          eq 14
    Pm     = F P F' + Q                             eq 15
    Sig    = C Pm C' + R                            eq 16
    K      = Pm C' Sig^-1                           eq 17
    P      = (I - K C) Pm                           eq 18
    Ups    = (I - K C)(F Ups_old + Phi)             eq 19
    Om     = C (F Ups_old + Phi)                    eq 20
    Lam    = (lambda Sig + Om S Om')^-1             eq 21
    G      = S Om' Lam                              eq 22
    S      = (S - S Om' Lam Om S) / lambda          eq 23
    ytil   = y - C xbar                             eq 24
    theta+ = theta + G ytil                         eq 25
    xhat   = xbar + K ytil + Ups (theta+ - theta)   eq 26
Orderings: ``predictive`` (Zhang) innovates against the prediction xbar = f(xhat) + B u + Phi theta;
``paper`` (the authors' code) innovates against the last xhat and predicts afterwards.
``services.twin.aekf_reference`` is this recursion as printed, one equation a line, for one
vessel; the tests hold the bank to it.

The bank carries the information matrix J = S^-1 instead of S: by the matrix inversion lemma
eqs 21-23 become J = lambda J + Om' Sig^-1 Om and G = S Om' Sig^-1 (Lam is never formed),
which needs one p x p inverse a step and no m x m one beyond Sig's.

Guards the paper lacks: inverses are Cholesky solves; P and J are computed from their upper
triangles (symmetric by construction); course innovations are wrapped into (-pi, pi];
forgetting (the lambda) acts only on the eigen-directions of theta's information that this step
excites, and theta and S are frozen when it excites none (without this S grows as lambda^-k
through a pause, or along a combination the motion does not show, and the next input step
throws theta wild); a fix can add variance to a measurement row (a course held at low speed is
no measurement); a step that would put a NaN or inf into the state (or
an innovation covariance that is not positive definite) resets that vessel instead of raising.
"""

import math
from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np

from services.twin import compiled
from services.twin.angles import wrap_pi
from services.twin.models import Model
from services.twin.straightline import (
    Program,
    add,
    backward_solve,
    cholesky,
    forward_solve,
    matmul,
    matvec,
    sub,
    symmetric,
    transpose,
)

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
    lam: float = 0.995  # forgetting factor lambda in (0, 1), per step
    # None: lambda per step, whatever the step (the paper). A duration: lambda is per that much
    # time, a step of dt forgets lambda^(dt / lam_dt_s): the memory is the same in seconds at
    # 1 Hz as at 5 Hz (per step, a 1 Hz receiver would remember five times longer).
    lam_dt_s: float | None = None
    adapt: float = 0.999  # online noise adaptation a; 1 turns it off
    guard: bool = True  # the excitation guard
    # An eigen-direction of the information this step carries about theta, Om' Sig^-1 Om, is
    # excited (forgotten, and theta moves along it) when its eigenvalue over (1 - lambda) (the
    # S^-1 it would hold S at if kept up) is above this; a theta direction is reported excited
    # when its marginal information is. It scales with dt^2 / R: pick it per model and rate.
    excitation_min: float = 1e-3

    def __post_init__(self) -> None:
        if self.ordering not in ("predictive", "paper"):
            raise ValueError(f"ordering must be 'predictive' or 'paper', got {self.ordering!r}")
        if not 0.0 < self.lam < 1.0:
            raise ValueError(f"lam must be in (0, 1), got {self.lam}")
        if self.lam_dt_s is not None and not self.lam_dt_s > 0.0:
            raise ValueError(f"lam_dt_s must be > 0 or None, got {self.lam_dt_s}")
        if not 0.0 < self.adapt <= 1.0:
            raise ValueError(f"adapt must be in (0, 1], got {self.adapt}")
        if not self.excitation_min >= 0.0:
            raise ValueError(f"excitation_min must be >= 0, got {self.excitation_min}")


@dataclass(frozen=True, slots=True)
class StepResult:
    """Per row of a ``step``, in the order of the ``slots`` given to it; the filter's arrays
    as that row left them (a vessel stepping twice has a row for each step)."""

    excited: np.ndarray  # (k, p) bool: theta directions this step could see
    frozen: np.ndarray  # (k,) bool: theta and S were held (no direction excited)
    reset: np.ndarray  # (k,) bool: the step went non-finite and the vessel was reset
    innovation: np.ndarray  # (k, m): y - C xbar (predictive) or y - C xhat (paper), wrapped
    x: np.ndarray  # (k, n)
    theta: np.ndarray  # (k, p)
    theta_std: np.ndarray  # (k, p)
    excitation: np.ndarray  # (k, p)


SYMMETRIC = ("P", "J", "Q", "R")  # stored whole, traced from the upper triangle
_RESULTS = ("innovation", "excited", "frozen", "finite")  # the step's outputs besides the state


def recursion(model: Model, cfg: AekfConfig, state: dict, y: list, r_extra: list, u: list, dt, xp) -> dict:
    """One AEKF step of one vessel, entry by entry (DESIGN 3.4). Runs on symbols once per model
    and tuning (``AekfBank`` compiles it, services.twin.straightline), so every structural zero
    of F, B and C costs nothing. Matrices are lists of rows.

    Sig^-1 is never formed: with the Cholesky factor Sig = L L' and the whitened
    W = L^-1 C Pm, Z = L^-1 Om, z = L^-1 ytil, the gain K = Pm C' Sig^-1 = W' L^-1 (eq 17)
    enters only as K C Pm = W'W, K Om = W'Z, K ytil = W'z and Om' Sig^-1 Om = Z'Z.
    """
    n, m, p = len(model.state_names), model.n_measured, len(model.theta_names)
    x, P, theta, J, Ups, Q, R = (state[k] for k in ("x", "P", "theta", "J", "Ups", "Q", "R"))
    u_eff = [(1.0 - theta[j]) * u[j] for j in range(len(model.theta_names))]  # (I - diag theta) u
    fx, F, B = model.entries(x, u_eff, dt, state["hull"], xp)  # f(xhat), F = d(f + B u_eff)/dx (eq 14), B
    Phi = [[-B[i][j] * u[j] for j in range(p)] for i in range(n)]  # Phi = -B diag(u)
    FP = matmul(F, P)
    Pm = symmetric(n, lambda i, j: sum(a * b for a, b in zip(FP[i], F[j])) + Q[i][j])  # eq 15: F P F' + Q
    CPm = Pm[:m]  # C = [I_m 0]: the measured states come first
    # eq 16: C Pm C' + R, plus the variance this fix adds to a row (a course held at low speed)
    Sig = symmetric(m, lambda i, j: Pm[i][j] + R[i][j] + (r_extra[i] if i == j else 0.0))
    FUPhi = add(matmul(F, Ups), Phi)
    Om = FUPhi[:m]  # eq 20: Om = C (F Ups_old + Phi)
    L = cholesky(Sig, xp)
    W, Z = forward_solve(L, CPm), forward_solve(L, Om)
    Wt = transpose(W)
    P_new = symmetric(n, lambda i, j: Pm[i][j] - sum(a * b for a, b in zip(Wt[i], Wt[j])))  # eq 18: (I - K C) Pm
    Ups_new = sub(FUPhi, matmul(Wt, Z))  # eq 19: (I - K C)(F Ups_old + Phi)

    # The information about theta this step carries, Om' Sig^-1 Om, judged by what it pins down:
    # its eigen-directions (a combination such as port minus starboard can be unseen while each
    # diagonal entry looks large) for forgetting and freezing, and each direction's marginal
    # information (with the other unknown) for ``excited``; levels are over (1 - lambda), the
    # S^-1 they would hold if kept up.
    Zt = transpose(Z)
    info = symmetric(p, lambda i, j: sum(a * b for a, b in zip(Zt[i], Zt[j])))
    lam = step_lambda(cfg, dt, xp)
    seen, level = _information_guard(info, lam, cfg, xp)
    excited = [lv >= cfg.excitation_min if cfg.guard else True for lv in level]
    frozen = xp.lnot(seen["any"]) if cfg.guard else 0.0
    projector = seen["projector"] if cfg.guard else [[1.0 if i == j else 0.0 for j in range(p)] for i in range(p)]
    # Eqs 21-23 in information form: J = D J D + Om' Sig^-1 Om, S = J^-1, G = S Om' Sig^-1,
    # with D = I + (lambda^1/2 - 1) Pi and Pi the projector on the eigen-directions this step
    # excites. When every direction is excited (D = lambda^1/2 I) this is exactly the paper's
    # Lam, G and S; an unexcited direction is not forgotten (it would wind up as lambda^-k).
    # Frozen (nothing excited): G = 0, J held. Masks enter as 0/1 factors, exact for finite
    # values (np.where branches per vessel).
    shrink = xp.sqrt(lam) - 1.0 if cfg.lam_dt_s else cfg.lam**0.5 - 1.0
    D = [[(1.0 if i == j else 0.0) + shrink * projector[i][j] for j in range(p)] for i in range(p)]
    DJ = matmul(D, J)
    J_new = symmetric(p, lambda i, j: sum(a * b for a, b in zip(DJ[i], D[j])) + info[i][j])

    x_pred = [f + bu for f, bu in zip(fx, matvec(B, u))]  # f(xhat) + B u
    if cfg.ordering == "predictive":
        xbar = [xp_i + pt for xp_i, pt in zip(x_pred, matvec(Phi, theta))]
        ytil = _innovation(model, y, xbar, xp)  # eq 24
    else:
        ytil = _innovation(model, y, x, xp)  # eq 24, against the last xhat (the authors' code)
    z = [row[0] for row in forward_solve(L, [[e] for e in ytil])]
    # G ytil = S Om' Sig^-1 ytil = J^-1 Z'z, solved with J's own Cholesky factor
    L_J = cholesky(J_new, xp)
    thawed = 1.0 - frozen
    dtheta = [g * thawed for g in backward_solve(L_J, [r[0] for r in forward_solve(L_J, [[e] for e in matvec(Zt, z)])])]
    J_new = symmetric(p, lambda i, j: J[i][j] * frozen + J_new[i][j] * thawed)
    theta_new = [t + dt_ for t, dt_ in zip(theta, dtheta)]  # eq 25: theta + G ytil
    K_ytil = matvec(Wt, z)
    Ups_dtheta = matvec(Ups_new, dtheta)
    if cfg.ordering == "predictive":  # eq 26
        x_new = [a + b + c for a, b, c in zip(xbar, K_ytil, Ups_dtheta)]
    else:  # eq 26 in the authors' ordering: f(xhat) + B u + Phi theta+ + K ytil + Ups G ytil
        x_new = [a + b + c + e for a, b, c, e in zip(x_pred, matvec(Phi, theta_new), K_ytil, Ups_dtheta)]
    x_new = [wrap_pi(v, xp) if angle else v for v, angle in zip(x_new, model.angle_states)]

    if cfg.adapt < 1.0:  # the authors' online noise adaptation, after K and Sig are formed
        a = cfg.adapt
        Q = symmetric(n, lambda i, j: a * Q[i][j] + (1.0 - a) * K_ytil[i] * K_ytil[j])
        R = symmetric(m, lambda i, j: a * R[i][j] + (1.0 - a) * (ytil[i] * ytil[j] + Pm[i][j]))
    excitation = [lam * e + (1.0 - lam) * lv for e, lv in zip(state["excitation"], level)]
    finite = xp.isfinite(sum(x_new) + sum(theta_new))
    new = {
        "x": x_new,
        "P": P_new,
        "theta": theta_new,
        "J": J_new,
        "Ups": Ups_new,
        "Q": Q,
        "R": R,
        "excitation": excitation,
    }
    return {"state": new, "innovation": ytil, "excited": excited, "frozen": frozen, "finite": finite}


def step_lambda(cfg: AekfConfig, dt, xp):
    """This step's forgetting factor: lambda, or lambda^(dt / lam_dt_s)."""
    if cfg.lam_dt_s is None:
        return cfg.lam
    return xp.exp(dt * (math.log(cfg.lam) / cfg.lam_dt_s))


def _information_guard(info: list, lam, cfg: AekfConfig, xp) -> tuple[dict, list]:
    """What a step's theta information (2 x 2, [[a, b], [b, c]]) pins down: ``any`` (its larger
    eigenvalue reaches the excitation level), the ``projector`` on its excited eigen-directions
    (I when both are, v v' with v the larger's unit eigenvector when only it is, else 0), and
    each direction's marginal level, the Schur complement det / (the other's diagonal) over
    (1 - lambda). Closed form: the tracer has no eigen-solver, and both models have p = 2."""
    if len(info) != 2:
        raise ValueError("the excitation guard is written for two theta directions")
    (a, b), (_, c) = info
    floor = cfg.excitation_min * (1.0 - lam)
    half_gap = 0.5 * (a - c)
    disc = xp.sqrt(half_gap * half_gap + b * b)
    l_max, l_min = 0.5 * (a + c) + disc, 0.5 * (a + c) - disc
    both = l_min >= floor
    one = (l_max >= floor) * (1.0 - both)
    # v ~ (l_max - c, b) when a >= c, else (b, l_max - a): the better-conditioned of the two forms
    first = a >= c
    v0 = xp.where(first, l_max - c, b)
    v1 = xp.where(first, b, l_max - a)
    # scaled to its larger entry first: through a pause the information decays towards the
    # smallest floats, where v0^2 + v1^2 underflows and its inverse is inf (and a mask times inf NaN)
    scale = xp.where(abs(v0) > abs(v1), abs(v0), abs(v1))
    scale = xp.where(scale > 0.0, scale, 1.0)
    w0, w1 = v0 / scale, v1 / scale
    inv = 1.0 / xp.where(w0 * w0 + w1 * w1 > 0.0, w0 * w0 + w1 * w1, 1.0)
    w = (w0, w1)
    projector = [[both * (1.0 if i == j else 0.0) + one * w[i] * w[j] * inv for j in range(2)] for i in range(2)]
    det = a * c - b * b  # Schur complement a - b^2 / c; with c = 0 (then b = 0 too) it is a
    marginal = [
        xp.where(other > 0.0, det / xp.where(other > 0.0, other, 1.0), own) / (1.0 - lam)
        for own, other in ((a, c), (c, a))
    ]
    return {"any": l_max >= floor, "projector": projector}, marginal


def _innovation(model: Model, y: list, predicted: list, xp) -> list:
    """y - C xhat, angles wrapped into (-pi, pi] before they touch K or G."""
    return [wrap_pi(a - b, xp) if angle else a - b for a, b, angle in zip(y, predicted, model.angle_states)]


@numba.njit(cache=True, error_model="numpy")
def _theta_std(rows, j0, lam, std):
    """Per row, theta's 1-sigma from J (columns j0.. of ``rows``: J00, J01, J10, J11): with
    forgetting, Cov(theta) ~ S / (1 + lambda) at equilibrium, S = J^-1 (2 x 2: the guard's p)."""
    for i in range(rows.shape[0]):
        a, b, d = rows[i, j0], rows[i, j0 + 1], rows[i, j0 + 3]
        det = a * d - b * b
        std[i, 0] = np.sqrt(d / det / (1.0 + lam))
        std[i, 1] = np.sqrt(a / det / (1.0 + lam))


_FLIP_SIGNS = np.array([[1.0, -1.0], [-1.0, 1.0]])


def _inv_sym(a: np.ndarray) -> np.ndarray:
    """Batched inverse of the small symmetric (p x p) theta matrices; closed form for 2 x 2."""
    if a.shape[-1] != 2:
        return np.linalg.inv(a)
    det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
    return a[:, ::-1, ::-1] * _FLIP_SIGNS / det[:, None, None]  # adj(a) / det(a), a symmetric


class AekfBank:
    """The AEKF of many vessels. Vessels live in slots; ``add``/``remove``/``reset`` touch one
    slot only, so a vessel can join, leave or restart without disturbing the others.

    All of a vessel's filter arrays and its hull (model parameters) are one column of a buffer
    (entries x capacity): the compiled recursion (services.twin.compiled) reads a stepping
    vessel's column, runs the traced program on its floats and writes the column back. ``x``, ``P``, ``theta``,
    ``J``, ``Ups``, ``Q``, ``R``, ``excitation`` and ``hull`` are views into the buffer, shaped
    (capacity, ...).
    """

    def __init__(self, model: Model, config: AekfConfig = AekfConfig(), capacity: int = 8) -> None:
        self.model = model
        self.config = config
        n, p, m = len(model.state_names), len(model.theta_names), model.n_measured
        self.n, self.p, self.m = n, p, m
        layout = {
            "x": (n,),
            "P": (n, n),
            "theta": (p,),
            "J": (p, p),
            "Ups": (n, p),
            "Q": (n, n),
            "R": (m, m),
            "excitation": (p,),
            "hull": (len(model.param_names),),
        }
        sizes = [int(np.prod(shape)) for shape in layout.values()]
        starts = np.cumsum([0] + sizes)
        self._fields = [(name, slice(a, b), shape) for (name, shape), a, b in zip(layout.items(), starts, starts[1:])]
        self._p0, self._q0 = _diag(config.p0, n), _diag(config.q0, n)
        self._r0, self._j0 = _diag(config.r0, m), np.linalg.inv(_diag(config.s0, p))
        self._buf = np.zeros((int(starts[-1]), max(1, capacity)))
        self.active = np.zeros(self._buf.shape[1], dtype=bool)
        self._bind()
        self._compile()
        self._start_over_rows(n, p, m)

    def _start_over_rows(self, n: int, p: int, m: int) -> None:
        """A vessel's fresh column (P0, J0 = S0^-1, Q0, R0, the rest 0), the rows a reset sets
        from it (all but the hull), the rows a restart does (x, P, Ups), the measured states'
        rows, the rows a step reports, and what a step that did not run reports (``_RESULTS``)."""
        rows = {name: np.arange(r.start, r.stop) for name, r, _ in self._fields}
        self._fresh = np.zeros(self._buf.shape[0])
        for name, value in (("P", self._p0), ("J", self._j0), ("Q", self._q0), ("R", self._r0)):
            self._fresh[rows[name]] = value.ravel()
        self._reset_rows = np.concatenate([r for name, r in rows.items() if name != "hull"])
        self._restart_rows = np.concatenate([rows["x"], rows["P"], rows["Ups"]])
        self._x_rows = rows["x"][:m]
        self._report_rows = np.concatenate([rows[name] for name in ("x", "theta", "J", "excitation")])
        self._blank = np.array([np.nan] * m + [0.0] * p + [1.0, 1.0])  # no innovation, frozen, finite

    def _bind(self) -> None:
        """Set ``self.<name>`` to views of the buffer, (capacity, *shape), for every array."""
        for name, rows, shape in self._fields:
            setattr(self, name, self._buf[rows].T.reshape((self._buf.shape[1], *shape)))

    _compiled: dict = {}  # (model type, config) -> (program, input rows, output rows, state outputs, kernel)

    def _compile(self) -> None:
        """Trace the recursion for this model and tuning into a straight-line program and
        compile it (once per model and tuning: every TwinGroup has a bank)."""
        key = (type(self.model), self.config)
        if key not in AekfBank._compiled:
            program, in_rows, out_rows, state = self._trace()
            source = compiled.kernel_source(program, in_rows, out_rows, state, _RESULTS, self.m, self.p)
            AekfBank._compiled[key] = program, in_rows, out_rows, state, compiled.load(source)
        self.program, self._in_rows, self._out_rows, self._state, self._kernel = AekfBank._compiled[key]

    def _trace(self) -> tuple:
        """The program; the buffer rows its state inputs come from; the buffer rows its written
        entries go to; and ``state``, the slice of its outputs that holds those entries. Its
        inputs are the state entries it reads, then y, u and dt. Its outputs are named
        (``program.outputs``): each field it writes (x, P, theta, J, Ups, Q and R when adapted,
        excitation), then ``innovation``, ``excited``, ``frozen`` and ``finite``."""
        reads = []  # (name, index) of each program input, in order
        for name, _, shape in self._fields:
            if name in SYMMETRIC:
                reads += [(name, (i, j)) for i in range(shape[0]) for j in range(i, shape[0])]
            else:
                reads += [(name, index) for index in np.ndindex(shape)]
        row_of = {
            (name, index): rows.start + int(np.ravel_multi_index(index, shape))
            for name, rows, shape in self._fields
            for index in np.ndindex(shape)
        }
        in_rows = np.array([row_of[r] for r in reads], dtype=np.intp)
        k_state, (m, p) = len(reads), (self.m, self.p)
        written: list[str] = []  # the fields the step writes, in buffer order

        def step(inputs, xp):
            state = {name: np.zeros(shape).tolist() for name, _, shape in self._fields}
            for (name, index), value in zip(reads, inputs):
                _place(state[name], index, value)
                if name in SYMMETRIC:
                    _place(state[name], index[::-1], value)
            y, r_extra = inputs[k_state : k_state + m], inputs[k_state + m : k_state + 2 * m]
            u, dt = inputs[k_state + 2 * m : k_state + 2 * m + p], inputs[-1]
            out = recursion(self.model, self.config, state, y, r_extra, u, dt, xp)
            outputs = {}
            for name, _, _ in self._fields:
                new = out["state"].get(name)
                if new is None or all(a is b for a, b in zip(_flat(new), _flat(state[name]))):
                    continue  # the hull, and Q and R without adaptation, are never written
                written.append(name)
                outputs[name] = _flat(new)
            return outputs | {name: out[name] for name in ("innovation", "excited", "frozen", "finite")}

        names = [_input_name(self.model, name, index) for name, index in reads]
        measured = self.model.state_names[:m]
        names += [f"y_{s}" for s in measured] + [f"r_extra_{s}" for s in measured]
        names += [f"u_{s}" for s in self.model.input_names] + ["dt"]
        program = Program(step, k_state + 2 * m + p + 1, name=f"aekf_{self.model.name}", input_names=names)
        shapes = {name: shape for name, _, shape in self._fields}
        out_rows = np.array(
            [row_of[name, index] for name in written for index in np.ndindex(shapes[name])], dtype=np.intp
        )
        first, last = program.outputs[written[0]], program.outputs[written[-1]]
        state = slice(first.start, last.stop)  # the written fields come first, one after another
        return program, in_rows, out_rows, state

    # --- slots -------------------------------------------------------------------------
    def add(self, y0: np.ndarray, theta0: np.ndarray | None = None, hull: np.ndarray | None = None) -> int:
        """Start a vessel at its first measurement (xhat0 = y0 on the measured states), with its
        own model parameters (``hull``, the model's defaults when None)."""
        slot = int(np.argmin(self.active))  # the first free slot
        if self.active[slot]:  # none: a quarter more, not double (doubling left 64 % spare at 10 000)
            slot, extra = self._buf.shape[1], max(64, self._buf.shape[1] // 4)
            self._buf = np.concatenate([self._buf, np.zeros((self._buf.shape[0], extra))], axis=1)
            self.active = np.concatenate([self.active, np.zeros(extra, dtype=bool)])
            self._bind()
        self.active[slot] = True
        self.reset(slot, y0, theta0)
        self.hull[slot] = self.model.default_params if hull is None else hull
        return slot

    def remove(self, slot: int) -> None:
        self.active[slot] = False

    def reset(self, slot: int, y0: np.ndarray, theta0: np.ndarray | None = None) -> None:
        """Restart one vessel from a measurement; ``theta0`` warm-starts the fault estimate.
        The vessel keeps its hull."""
        self._start_over(slot, self._reset_rows, y0)
        if theta0 is not None:
            self.theta[slot] = theta0

    def restart_state(self, slot: int, y0: np.ndarray) -> None:
        """Re-initialise the state (x, P, Ups) from a measurement, keeping what the filter has
        learned about the faults (theta, S, the adapted Q and R): after a long gap the motion
        is unknown, the propellers are not. (``step`` does this for a row it is told restarts.)"""
        self._start_over(slot, self._restart_rows, y0)

    def _start_over(self, slot: int, rows: np.ndarray, y0) -> None:
        self._buf[rows, slot] = self._fresh[rows]
        self.x[slot, : self.m] = np.nan_to_num(np.asarray(y0, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)

    def S(self, slots) -> np.ndarray:
        """The paper's S = J^-1 for the given slots, (k, p, p)."""
        return _inv_sym(self.J[np.atleast_1d(slots)])

    def theta_std(self, slots) -> np.ndarray:
        """1-sigma of theta: with forgetting, Cov(theta) ~ S / (1 + lambda) at equilibrium."""
        J = compiled.contiguous(self.J[np.atleast_1d(slots)].reshape(-1, self.p * self.p))
        std = np.empty((len(J), self.p))
        _theta_std(J, 0, self.config.lam, std)
        return std

    # --- the recursion ------------------------------------------------------------------
    def step(self, slots, y: np.ndarray, u: np.ndarray, dt_s: np.ndarray, r_extra=None, restart=None) -> StepResult:
        """One AEKF step a row, in row order, for the vessels in ``slots`` (a vessel may step
        more than once) with measurements y (k, m), inputs u (k, p) and time since their last
        step dt (k,); ``r_extra`` (k, m) is variance these fixes add to R's diagonal (0 when
        None); a row with ``restart`` (k,) is not stepped but restarts its state from y
        (``restart_state``). The compiled program reads and writes each vessel's buffer
        column in place; a step that goes non-finite starts its vessel again from its
        measurement (``reset``), unjudged."""
        slots = compiled.contiguous(np.reshape(slots, -1), np.intp)
        k, m, p = len(slots), self.m, self.p
        y = compiled.contiguous(np.reshape(y, (k, m)))
        u = compiled.contiguous(np.reshape(u, (k, p)))
        dt = compiled.contiguous(np.reshape(dt_s, k))
        extra = np.zeros((k, m)) if r_extra is None else compiled.contiguous(np.reshape(r_extra, (k, m)))
        restart = np.zeros(k, bool) if restart is None else compiled.contiguous(restart, bool)
        out = np.empty((k, m + p + 2))  # innovation, excited, frozen, finite (_RESULTS)
        report = np.empty((k, len(self._report_rows)))  # x, theta, J, excitation
        rows = (self._restart_rows, self._reset_rows, self._x_rows, self._blank, self._report_rows)
        self._kernel(self._buf, slots, y, extra, u, dt, restart, self._fresh, *rows, out, report)
        std = np.empty((k, p))
        n = self.n
        _theta_std(report, n + p, self.config.lam, std)
        return StepResult(
            excited=out[:, m : m + p] != 0.0,
            frozen=out[:, m + p] != 0.0,
            reset=out[:, m + p + 1] == 0.0,
            innovation=out[:, :m],
            x=report[:, :n],
            theta=report[:, n : n + p],
            theta_std=std,
            excitation=report[:, n + p + p * p :],
        )


def program_source(model: Model, config: AekfConfig) -> str:
    """The step ``AekfBank`` runs for a model and tuning, as Python for a reader (``propwatch
    program``): a legend, then the traced program with its inputs and outputs by name."""
    program = AekfBank(model, config, capacity=1).program
    n, m = len(model.state_names), model.n_measured
    states = ", ".join(f"{i} {name}" for i, name in enumerate(model.state_names))
    thetas = ", ".join(f"{j} {name}" for j, name in enumerate(model.theta_names))
    legend = [
        f"The AEKF step of the {model.name} model (services.twin.aekf.recursion), traced into a",
        "straight-line program (services.twin.straightline): one scalar operation a line, the",
        "structural zeros and ones of F, B and C folded away. AekfBank runs it compiled",
        "(services.twin.compiled): a loop over the vessels that step, each on its own floats.",
        f"Tuning: ordering={config.ordering}, lambda={config.lam}"
        f"{f' per {config.lam_dt_s} s' if config.lam_dt_s else ' per step'}, adapt={config.adapt}"
        f"{' (off)' if config.adapt == 1.0 else ''}, guard={'on' if config.guard else 'off'},"
        f" excitation_min={config.excitation_min}.",
        f"States i (x; rows and columns of P, Q; rows of Ups): {states}.",
        f"Measured (y = C x with C = [I_{m} 0]; rows and columns of R): states 0-{m - 1}{' (all)' if m == n else ''}.",
        f"theta j (theta, excitation; rows and columns of J = S^-1; columns of Ups): {thetas}.",
        "P, J, Q and R are symmetric: only their upper triangles are inputs (P_0_1 is P[0][1] = P[1][0]).",
        f"{program.n_lines} lines.",
    ]
    return "".join(f"# {line}\n" for line in legend) + program.render()


def _input_name(model: Model, field: str, index: tuple) -> str:
    """A program input's name: a vector entry by the model's name for it (x_north_m, theta_port,
    hull_m11_kg), a matrix entry by its indices (P_0_1 is P[0][1])."""
    labels = {
        "x": model.state_names,
        "theta": model.theta_names,
        "excitation": model.theta_names,
        "hull": model.param_names,
    }
    if len(index) == 1:
        return f"{field}_{labels[field][index[0]]}"
    return f"{field}_{'_'.join(map(str, index))}"


def _place(nested: list, index: tuple, value) -> None:
    """nested[i][j]... = value."""
    for i in index[:-1]:
        nested = nested[i]
    nested[index[-1]] = value


def _flat(nested: list) -> list:
    return [v for item in nested for v in (_flat(item) if isinstance(item, list) else [item])]
