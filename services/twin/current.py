"""The water's current from the turns a vessel makes, and its fixes in the water's frame.

The twin's models move a hull through the water along its course, but GNSS measures motion
over the ground: in a current c the ground velocity is v = U h + c, with U the speed through
the water and h the unit heading. A vessel turning at a steady speed through the water traces
a circle in velocity space centred on c: |v - c| = U. Taubin's circle fit over an
exponentially weighted window of the fixes' velocity vectors (``_fit``, from running sums a
vessel) gives c, and the residuals and the arc's geometry how well it is pinned. The fit needs
no loss estimate, so it cannot mistake a failing propeller for a current; it needs the heading
to change at one speed through the water (the commanded thrust, through the hull's surge law,
tells it when that speed changed). On a straight leg it is not taken and the current is held at
what the last turns showed (at first 0: no current); where the turns show it, a fit pinned to
within ``std_max_mps`` moves the current the twin uses towards it. Until a fit has pinned the
current, a vessel that turns says so (``current_unknown``): its common loss is not judged. On
by default (``CurrentConfig.enabled``; docs/design.md 3.1b says why and what it costs).

The twin then judges each fix in the water's frame: velocity v - c (its length and direction
are the speed and course through the water the models expect) and position less the drift the
current carried the vessel (the integral of c). With no current found this is the identity.
"""

import math
from dataclasses import dataclass

import numba
import numpy as np

from services.twin.columns import Columns
from services.twin.compiled import contiguous


@dataclass(frozen=True, slots=True)
class CurrentConfig:
    # On by default: in the seeded campaign (docs/evaluation.md) it cut the healthy runs' false
    # propeller alerts in a moderate sea from 18 to 4 and their efficiency alerts from 120 to 7,
    # and left straight legs as they were.
    enabled: bool = True
    window_s: float = 60.0  # the fit's memory (exponential weights)
    window_fixes: float = 300.0  # and at least this many fixes: a 1 Hz receiver's memory is longer
    std_max_mps: float = 0.03  # a fit is taken when it pins each component of c this well (1-sigma)
    smooth_s: float = 10.0  # the current used moves towards a taken fit with this time constant
    max_mps: float = 2.0  # a fitted current beyond this is no current but a misfit
    min_samples: float = 20.0  # weighted fixes in the window before a fit counts
    # the fit assumes one speed through the water: a thrust that moved this far (relative, its
    # mean over thrust_tau_s: a shorter one moves with the waves) from where the window started
    # starts the window anew
    regime_change: float = 0.3
    thrust_tau_s: float = 10.0
    # and within the window the speed through the water that the commanded thrust sets by the
    # hull's surge law (its mean over speed_tau_s: longer than a wave, to which the autopilot
    # answers with thrust) spread by at most this share of its mean, or the window shows no
    # current: a survey line's turn, where the hull slows, and a loss the autopilot answers with
    # more thrust, are no circle about a current
    speed_spread_max: float = 0.05
    speed_tau_s: float = 3.0
    # a current must explain this share of the variance of |v|^2 over the window (against
    # "no current": one speed whatever the heading), or the window shows none
    explained_min: float = 0.5
    # the spread (std) of the window's velocities, as a share of their mean speed, beyond which
    # a vessel turns enough for a current it has not yet pinned down to move its estimates:
    # until a fit pins one (or none), the common loss is not judged (status current_unknown)
    turning: float = 0.2

    def __post_init__(self) -> None:
        names = (
            "window_s", "window_fixes", "std_max_mps", "smooth_s", "max_mps", "min_samples", "regime_change",
            "thrust_tau_s", "speed_spread_max", "speed_tau_s", "turning",
        )  # fmt: skip
        for name in names:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"current.{name} must be finite and > 0, got {value}")
        if not 0.0 <= self.explained_min < 1.0:
            raise ValueError(f"current.explained_min must be in [0, 1), got {self.explained_min}")


# weighted sums, z = x^2 + y^2, and of the speed through the water the thrust sets (the fixes
# where it sets one: their weight, the speed and its square)
_SUMS = ("n", "x", "y", "xx", "xy", "yy", "xz", "yz", "z", "zz", "n_u", "u", "uu")


def current_columns(capacity: int = 1) -> Columns:
    """Each vessel's fit: the weighted sums of its velocity vectors' moments (``_SUMS``), the
    time of its last fix, the current used (m/s, north and east) and the drift it carried (m)."""
    return Columns(
        capacity,
        sums=(0.0, float, len(_SUMS)),
        t=(np.nan, float),
        thrust=(np.nan, float),  # the thrust's recent mean, N
        thrust_ref=(np.nan, float),  # and where it was when the window started
        thrust_speed=(np.nan, float),  # its mean over speed_tau_s, N
        current=(0.0, float, 2),
        drift=(0.0, float, 2),
        settled=(False, bool),  # a fit has pinned the current (or its absence) since the fit (re)started
    )


def to_water_frame(cols: Columns, rows, t_s, north_m, east_m, sog_mps, cog_rad, thrust_n, hull, cfg, min_speed_mps):
    """Add each fix to its row (a row's fixes in time order) and return their north_m, east_m,
    speed_mps and course_rad in the water's frame, the current used (k, 2) and whether it is
    still unknown where the vessel turns (k,). ``thrust_n`` (k, 2): the propellers' commanded
    thrust over the step the fix ends, whose changes, through the surge drag of ``hull``
    (columns d_u_nspm, d_uu_ns2pm2, surge_bias_n of the rows), say when the speed through the
    water changed. Commanded, not what the twin reads they deliver: a
    weave across the current read as a loss that comes and goes would otherwise move the thrust
    with the weave and start the window anew, and the fit and the filter would feed each other.
    Without the thrust (None: a GNSS-only twin) nothing tells a change of speed from a current,
    so none is fitted and the frame stays the ground's, as it does when the config is not
    enabled."""
    k = len(rows)
    current, unknown = np.zeros((k, 2)), np.zeros(k, bool)
    if not cfg.enabled:
        return north_m, east_m, sog_mps, cog_rad, current, unknown
    thrust = np.full(k, np.nan) if thrust_n is None else thrust_n.sum(axis=1)
    out = np.empty((k, 4))
    limits = (
        cfg.window_s,
        cfg.window_fixes,
        cfg.std_max_mps,
        cfg.smooth_s,
        cfg.max_mps,
        cfg.min_samples,
        float(min_speed_mps),
    )
    regime = (cfg.regime_change, cfg.thrust_tau_s, cfg.explained_min)
    gates = (cfg.turning, cfg.speed_tau_s, cfg.speed_spread_max)
    _update_rows(
        *(cols.sums, cols.t, cols.thrust, cols.thrust_ref, cols.thrust_speed, cols.current, cols.drift, cols.settled),
        contiguous(rows, np.intp),
        *(contiguous(v) for v in (t_s, north_m, east_m, sog_mps, cog_rad, thrust)),
        *(contiguous(v) for v in (hull.d_u_nspm, hull.d_uu_ns2pm2, hull.surge_bias_n)),
        *limits,
        *regime,
        *gates,
        *(out, current, unknown),
    )
    return out[:, 0], out[:, 1], out[:, 2], out[:, 3], current, unknown


@numba.njit(cache=True, error_model="numpy")
def _update_rows(
    sums,
    t,
    thrust_mean,
    thrust_ref,
    thrust_speed,
    current,
    drift,
    settled,
    rows,
    t_s,
    north,
    east,
    sog,
    cog,
    thrust,
    d_u,
    d_uu,
    bias,
    window_s,
    window_fixes,
    std_max,
    smooth_s,
    max_mps,
    min_n,
    min_speed,
    regime_change,
    thrust_tau_s,
    explained_min,
    turning,
    speed_tau_s,
    speed_spread_max,
    out,
    current_out,
    unknown,
):
    """to_water_frame's loop: each row's window ages by the time since its last fix and takes the fix."""
    for i in range(rows.shape[0]):
        row = rows[i]
        s = sums[row]
        dt = t_s[i] - t[row]
        if not (dt > 0.0 and dt <= 5.0 * window_s):  # first fix, a clock restart or a long gap
            s[:] = 0.0
            dt = 0.0
            settled[row] = False
            thrust_mean[row] = math.nan
        else:
            drift[row, 0] += current[row, 0] * dt
            drift[row, 1] += current[row, 1] * dt
            s *= math.exp(-min(dt / window_s, 1.0 / window_fixes))  # the window ages
        t[row] = t_s[i]
        # the thrust of the step the fix ends: none for a fix that starts a history (whether
        # its command came with it or before it), whose level the next fix's starts
        push = thrust[i] if dt > 0.0 else math.nan
        if math.isfinite(push):  # a new speed through the water: a new window
            if math.isfinite(thrust_mean[row]):
                thrust_mean[row] += (1.0 - math.exp(-dt / thrust_tau_s)) * (push - thrust_mean[row])
                thrust_speed[row] += (1.0 - math.exp(-dt / speed_tau_s)) * (push - thrust_speed[row])
            else:
                thrust_mean[row] = thrust_ref[row] = thrust_speed[row] = push
            if abs(thrust_mean[row] - thrust_ref[row]) > regime_change * max(abs(thrust_ref[row]), 1.0):
                s[:] = 0.0
                thrust_ref[row] = thrust_mean[row]
        x, y = sog[i] * math.cos(cog[i]), sog[i] * math.sin(cog[i])
        if sog[i] >= min_speed and math.isfinite(push):  # slower, the receiver's COG is noise
            z = x * x + y * y
            s[0] += 1.0
            s[1] += x
            s[2] += y
            s[3] += x * x
            s[4] += x * y
            s[5] += y * y
            s[6] += x * z
            s[7] += y * z
            s[8] += z
            s[9] += z * z
            speed = water_speed_mps(thrust_speed[row] + bias[i], d_u[i], d_uu[i])
            if math.isfinite(speed):
                s[10] += 1.0
                s[11] += speed
                s[12] += speed * speed
            pinned, c_n, c_e = _fit(s, std_max, max_mps, min_n, min_speed, explained_min)
            if pinned > 1 and s[12] * s[10] - s[11] * s[11] > speed_spread_max * speed_spread_max * s[11] * s[11]:
                pinned = 1  # the hull's speed changed in the window: no circle about a current
            settled[row] = settled[row] or pinned > 0
            if pinned == 2 and dt > 0.0:
                gain = 1.0 - math.exp(-dt / smooth_s)
                current[row, 0] += gain * (c_n - current[row, 0])
                current[row, 1] += gain * (c_e - current[row, 1])
        w_n, w_e = x - current[row, 0], y - current[row, 1]
        out[i, 0], out[i, 1] = north[i] - drift[row, 0], east[i] - drift[row, 1]
        out[i, 2], out[i, 3] = math.sqrt(w_n * w_n + w_e * w_e), math.atan2(w_e, w_n)
        current_out[i, 0], current_out[i, 1] = current[row, 0], current[row, 1]
        if not settled[row] and math.isfinite(push) and s[0] > 0.0:
            mean_n, mean_e = s[1] / s[0], s[2] / s[0]
            spread = s[3] / s[0] - mean_n * mean_n + s[5] / s[0] - mean_e * mean_e
            unknown[i] = spread > turning * turning * (mean_n * mean_n + mean_e * mean_e)


@numba.njit(cache=True)
def water_speed_mps(push_n, d_u_nspm, d_uu_ns2pm2):
    """The speed through the water at which the hull's surge drag balances a push (thrust and
    surge bias) held: d_u U + d_uu U^2 = push, in the form without cancellation; NaN where
    nothing pushes the hull ahead."""
    if not push_n > 0.0:
        return math.nan
    return 2.0 * push_n / (d_u_nspm + math.sqrt(d_u_nspm * d_u_nspm + 4.0 * d_uu_ns2pm2 * push_n))


@numba.njit(cache=True, error_model="numpy")
def _fit(s, std_max, max_mps, min_n, min_speed, explained_min):
    """(pinned, c_N, c_E): the circle through the window's velocity vectors by Taubin's fit
    (G. Taubin, IEEE PAMI 13, 1991: the algebraic fit normalised by its gradient, nearly free
    of the bias the plain algebraic fit has on a short, noisy arc), solved as the smallest root
    of its characteristic polynomial by Newton's method from 0 (N. Chernov's formulation), from
    the centred moments. pinned: 0 when the window pins nothing (too few fixes, the hull not
    moving through the water, a component of c less sure than std_max from the residual and the
    arc's geometry, the fit's Fisher information, or an implausible current); 1 when it pins
    that there is no current (one does not explain the speeds); 2 when it pins one, to take."""
    n = s[0]
    if n < min_n:
        return 0, 0.0, 0.0
    ex, ey, exx, exy, eyy, exz, eyz, ez, ezz = (
        s[1] / n,
        s[2] / n,
        s[3] / n,
        s[4] / n,
        s[5] / n,
        s[6] / n,
        s[7] / n,
        s[8] / n,
        s[9] / n,
    )
    # centred: X = x - ex, Y = y - ey, Z = X^2 + Y^2 = z - 2 ex x - 2 ey y + k
    k = ex * ex + ey * ey
    mxx, myy, mxy = exx - ex * ex, eyy - ey * ey, exy - ex * ey
    mz = mxx + myy
    exZ = exz - 2.0 * ex * exx - 2.0 * ey * exy + k * ex
    eyZ = eyz - 2.0 * ex * exy - 2.0 * ey * eyy + k * ey
    mxz, myz = exZ - ex * mz, eyZ - ey * mz
    mzz = (
        ezz
        + 4.0 * ex * ex * exx
        + 4.0 * ey * ey * eyy
        + k * k
        - 4.0 * ex * exz
        - 4.0 * ey * eyz
        + 2.0 * k * ez
        + 8.0 * ex * ey * exy
        - 4.0 * k * ex * ex
        - 4.0 * k * ey * ey
    )
    cov_xy = mxx * myy - mxy * mxy
    a3 = 4.0 * mz
    a2 = -3.0 * mz * mz - mzz
    a1 = mzz * mz + 4.0 * cov_xy * mz - mxz * mxz - myz * myz - mz * mz * mz
    a0 = mxz * mxz * myy + myz * myz * mxx - mzz * cov_xy - 2.0 * mxz * myz * mxy + mz * mz * cov_xy
    root, value = 0.0, 1e300
    for _ in range(20):
        previous = value
        value = a0 + root * (a1 + root * (a2 + root * a3))
        if abs(value) > abs(previous):  # diverging: Taubin's root is lost, take the plain fit's
            root = 0.0
            break
        slope = a1 + root * (2.0 * a2 + root * 3.0 * a3)
        if slope == 0.0:
            break
        step = value / slope
        root -= step
        if abs(step) <= 1e-12 * max(abs(root), 1e-12):
            break
    root = max(root, 0.0)
    det = root * root - root * mz + cov_xy
    if not abs(det) > 1e-15:  # one heading (a straight leg): no circle
        return 0, 0.0, 0.0
    c_n = (mxz * (myy - root) - myz * mxy) / det / 2.0 + ex
    c_e = (myz * (mxx - root) - mxz * mxy) / det / 2.0 + ey
    radius2 = (c_n - ex) ** 2 + (c_e - ey) ** 2 + mz
    # the algebraic residual e = z - 2 c . v + |c|^2 - R^2, its mean square from the moments
    px, py, q = -2.0 * c_n, -2.0 * c_e, c_n * c_n + c_e * c_e - radius2
    residual = (
        ezz
        + 2.0 * px * exz
        + 2.0 * py * eyz
        + 2.0 * q * ez
        + px * px * exx
        + 2.0 * px * py * exy
        + py * py * eyy
        + 2.0 * q * px * ex
        + 2.0 * q * py * ey
        + q * q
    )
    # geometric: the radial residual's variance is e's over (2 R)^2, and the fit's information
    # on (c, R) is sum [u 1]' [u 1] over the unit vectors u = (v - c) / R: a short arc pins c badly
    if not radius2 > min_speed * min_speed:
        return 0, 0.0, 0.0
    radius = math.sqrt(radius2)
    var_r = max(residual, 0.0) / (4.0 * radius2)
    dx, dy = ex - c_n, ey - c_e  # means of v - c
    uxx = (mxx + dx * dx) / radius2
    uyy = (myy + dy * dy) / radius2
    uxy = (mxy + dx * dy) / radius2
    # each component's variance is var_r times the diagonal of the information's inverse, from
    # its Cholesky factor L (inverse diagonal = column sums of squares of L^-1), written out for
    # 3 x 3: a pivot that is not clearly positive is an arc that pins nothing
    ax, ay = dx / radius, dy / radius
    a00, a10, a11, a20, a21, a22 = n * uxx, n * uxy, n * uyy, n * ax, n * ay, n
    if not a00 > 1e-12 * max(a00, 1.0):
        return 0, 0.0, 0.0
    l00 = math.sqrt(a00)
    l10, l20 = a10 / l00, a20 / l00
    d = a11 - l10 * l10
    if not d > 1e-12 * max(a11, 1.0):
        return 0, 0.0, 0.0
    l11 = math.sqrt(d)
    l21 = (a21 - l20 * l10) / l11
    d = a22 - l20 * l20 - l21 * l21
    if not d > 1e-12 * max(a22, 1.0):
        return 0, 0.0, 0.0
    l22 = math.sqrt(d)
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    m10 = -l10 * m00 * m11
    m21 = -l21 * m11 * m22
    m20 = -(l20 * m00 + l21 * m10) * m22
    if var_r * (m00 * m00 + m10 * m10 + m20 * m20) > std_max * std_max:
        return 0, 0.0, 0.0
    if var_r * (m11 * m11 + m21 * m21) > std_max * std_max:
        return 0, 0.0, 0.0
    # plausible: the vessel outruns the current (it could not hold a course otherwise), and the
    # current explains the window's speeds better than one speed whatever the heading does
    if c_n * c_n + c_e * c_e > min(max_mps * max_mps, radius2):
        return 0, 0.0, 0.0
    if residual > (1.0 - explained_min) * (ezz - ez * ez):
        return 1, 0.0, 0.0  # pinned: no current
    return 2, c_n, c_e
