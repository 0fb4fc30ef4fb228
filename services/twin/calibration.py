"""Learning the hull (DESIGN 3.3b): least squares on the otter model's surge and yaw rows.

On a healthy log with commands, with U = SOG and r = d(course)/dt from local quadratic fits:
    surge:  T_port + T_stbd - m11 U'  =  d_u U + d_uu |U| U - b   (b: surge bias, N)
    yaw:    l (T_port - T_stbd)       =  m33 r' + d_r r + d_ruu U^2 r + d_rr |r| r
The thrusts are the twin's own (a book-hull otter Twin run over the log), so the learned hull
is consistent with what the twin will see. What the log cannot show is kept at the base value
and said so: a steady speed fits b alone (d_u and b are collinear at one speed), a narrow spread
of speeds d_u and b, a wide one the quadratic drag too; a log without turns fits no yaw term,
one whose turns are all at one speed no d_ruu (the damping a turning hull's sway adds).
The speeds the log ran at (its 2nd to 98th percentile) are the hull's learned range: beyond it
the twin says ``hull_out_of_range`` rather than read an extrapolated drag as a loss. The result
is frozen: drag is never estimated online beside theta (at constant thrust it is
indistinguishable from a loss on both propellers).
"""

from dataclasses import dataclass, field

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from services.twin.otter_params import OtterParams
from services.twin.twin import FixRejected, Twin, TwinConfig

MIN_SPEED_SPREAD_MPS = 0.15  # std of U below which d_u is not fitted
MIN_QUADRATIC_SPREAD_MPS = 0.25  # and below which d_uu is not
MIN_RATE_SPREAD_RADPS = 0.01  # std of r below which yaw is not fitted
MIN_SPEED_MPS = 0.5  # COG-derived rates are noise below this


@dataclass
class RowFit:
    fitted: list[str]  # parameter names fitted; the rest kept
    r_squared: float
    rms_residual: float
    samples: int
    note: str = ""


@dataclass
class Calibration:
    params: OtterParams
    surge: RowFit
    yaw: RowFit
    speed_std_mps: float
    rate_std_radps: float
    duration_s: float
    rejected: dict = field(default_factory=dict)

    def summary(self) -> str:
        lines = [
            f"learned from {self.duration_s:.0f} s: speed std {self.speed_std_mps:.3f} m/s, "
            f"course-rate std {self.rate_std_radps:.4f} rad/s",
        ]
        for name, row in (("surge", self.surge), ("yaw", self.yaw)):
            fitted = ", ".join(row.fitted) if row.fitted else "nothing"
            lines.append(
                f"{name}: fitted {fitted}; R^2 {row.r_squared:.3f}, rms {row.rms_residual:.3g} over {row.samples}"
                f" samples{'; ' + row.note if row.note else ''}"
            )
        p = self.params
        lines.append(
            f"hull: d_u {p.d_u_nspm:.2f} N s/m, d_uu {p.d_uu_ns2pm2:.2f} N s^2/m^2, "
            f"surge bias {p.surge_bias_n:+.2f} N, m33 {p.m33_kgm2:.2f} kg m^2, d_r {p.d_r_nms:.2f} N m s, "
            f"d_rr {p.d_rr_nms2:.1f} N m s^2, d_ruu {p.d_ruu_ns3pm:.1f} N s^3/m; "
            f"learned at {p.u_min_mps:.2f}-{p.u_max_mps:.2f} m/s"
        )
        return "\n".join(lines)


def local_derivatives(
    t_s: np.ndarray, values: np.ndarray, half_window: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(value, first, second derivative) at each sample from a least-squares quadratic over the
    2 h + 1 samples around it (Savitzky-Golay for uneven times). Edges are NaN."""
    out = np.full((3, len(t_s)), np.nan)
    width = 2 * half_window + 1
    if len(t_s) < width:
        return out[0], out[1], out[2]
    tw = sliding_window_view(t_s, width)
    dt = tw - tw[:, half_window : half_window + 1]
    V = np.stack((np.ones_like(dt), dt, dt * dt), axis=2)  # (windows, width, 3)
    rhs = sliding_window_view(values, width)[:, :, None]
    coef = np.linalg.solve(V.transpose(0, 2, 1) @ V, V.transpose(0, 2, 1) @ rhs)[:, :, 0]
    out[:, half_window:-half_window] = (coef * [1.0, 1.0, 2.0]).T
    return out[0], out[1], out[2]


def _fit(design: np.ndarray, target: np.ndarray, names: list[str]) -> tuple[dict[str, float], RowFit]:
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    residual = target - design @ coef
    ss_tot = float(np.sum((target - target.mean()) ** 2))
    r2 = 1.0 - float(residual @ residual) / ss_tot if ss_tot > 0 else float("nan")
    return dict(zip(names, coef.tolist())), RowFit(names, r2, float(np.sqrt(np.mean(residual**2))), len(target))


def _fit_surge(speed, target, base: OtterParams, speed_std: float) -> tuple[dict[str, float], RowFit]:
    """The surge row with the terms the spread of speeds supports (the rest kept at base)."""
    columns = {"d_u_nspm": speed, "d_uu_ns2pm2": np.abs(speed) * speed, "surge_bias_n": -np.ones(len(speed))}
    if speed_std >= MIN_QUADRATIC_SPREAD_MPS:
        names = ["d_u_nspm", "d_uu_ns2pm2", "surge_bias_n"]
        fit, row = _fit(np.stack([columns[n] for n in names], axis=1), target, names)
        if fit["d_uu_ns2pm2"] >= 0.0 and fit["d_u_nspm"] > 0.0:
            return fit, row
        note = "the quadratic drag fitted was not physical: linear drag only"
    elif speed_std >= MIN_SPEED_SPREAD_MPS:
        note = f"speeds spread too little (std {speed_std:.3f} < {MIN_QUADRATIC_SPREAD_MPS} m/s) for quadratic drag"
    else:
        fit, row = _fit(
            columns["surge_bias_n"][:, None],
            target - base.d_u_nspm * speed - base.d_uu_ns2pm2 * speed * np.abs(speed),
            ["surge_bias_n"],
        )
        row.note = (
            f"speed too steady (std {speed_std:.3f} < {MIN_SPEED_SPREAD_MPS} m/s) to separate drag from bias: d_u kept"
        )
        return fit, row
    names = ["d_u_nspm", "surge_bias_n"]
    fit, row = _fit(
        np.stack([columns[n] for n in names], axis=1), target - base.d_uu_ns2pm2 * columns["d_uu_ns2pm2"], names
    )
    row.note = note
    return fit, row


def calibrate(fixes, base: OtterParams = OtterParams(), half_window: int = 12) -> Calibration:
    """Fit the hull on fixes (t_s, lat_deg, lon_deg, sog_mps, cog_deg, port_rpm_cmd, stbd_rpm_cmd)
    of a healthy run. Raises ValueError when too little of it is usable."""
    twin = Twin(TwinConfig(model="otter", hull=base))
    rows = []
    for t, lat, lon, sog, cog, port, stbd in fixes:
        try:
            est = twin.feed(t, lat, lon, sog, cog, commands=(port, stbd))
        except FixRejected:
            continue  # counted in twin.rejections
        rows.append((t, sog, est.state["course_rad"], est.inputs["thrust_port_n"], est.inputs["thrust_stbd_n"]))
    if len(rows) < 4 * half_window:
        raise ValueError(f"calibration needs at least {4 * half_window} usable fixes, got {len(rows)}")
    t, sog, course, t_port, t_stbd = np.array(rows).T
    course = np.unwrap(course)
    speed, accel, _ = local_derivatives(t, sog, half_window)
    _, rate, rate_dot = local_derivatives(t, course, half_window)
    # the thrust of step m is the mean over (t_m-1, t_m]: centre it on the samples it drives
    thrust_sum = 0.5 * (np.r_[t_port[1:] + t_stbd[1:], np.nan] + (t_port + t_stbd))
    thrust_diff = 0.5 * (np.r_[t_port[1:] - t_stbd[1:], np.nan] + (t_port - t_stbd))
    ok = np.isfinite(speed + accel + rate + rate_dot + thrust_sum) & (sog > MIN_SPEED_MPS)
    if ok.sum() < 2 * half_window:
        raise ValueError(f"calibration: only {int(ok.sum())} samples above {MIN_SPEED_MPS} m/s")
    speed_std, rate_std = float(np.std(speed[ok])), float(np.std(rate[ok]))

    values = {name: getattr(base, name) for name in base.__struct_fields__}
    surge_target = thrust_sum[ok] - base.m11_kg * accel[ok]
    fit, surge = _fit_surge(speed[ok], surge_target, base, speed_std)
    values.update(fit)
    values["u_min_mps"], values["u_max_mps"] = (float(v) for v in np.percentile(speed[ok], [2.0, 98.0]))

    yaw_names = ["m33_kgm2", "d_r_nms", "d_rr_nms2", "d_ruu_ns3pm"]
    if rate_std >= MIN_RATE_SPREAD_RADPS:
        columns = {
            "m33_kgm2": rate_dot[ok],
            "d_r_nms": rate[ok],
            "d_rr_nms2": np.abs(rate[ok]) * rate[ok],
            "d_ruu_ns3pm": speed[ok] * speed[ok] * rate[ok],
        }
        target = base.lever_m * thrust_diff[ok]
        if speed_std < MIN_SPEED_SPREAD_MPS:  # at one speed, d_ruu U^2 is part of d_r
            target = target - base.d_ruu_ns3pm * columns["d_ruu_ns3pm"]
            yaw_names.remove("d_ruu_ns3pm")
        fit, yaw = _fit(np.stack([columns[n] for n in yaw_names], axis=1), target, yaw_names)
        # d_r and d_ruu may be negative (the Munk moment (m11 - m22) u v of a turning hull, its
        # sway v ~ u r, is a negative damping growing with U^2); inertia must be positive and the
        # quadratic term dissipative. d_r is always fitted: the loop ends.
        while fit.get("m33_kgm2", 1.0) <= 0.0 or fit.get("d_rr_nms2", 0.0) < 0.0:
            kept = "m33_kgm2" if fit.get("m33_kgm2", 1.0) <= 0.0 else "d_rr_nms2"
            target = target - getattr(base, kept) * columns[kept]
            yaw_names.remove(kept)
            fit, yaw = _fit(np.stack([columns[n] for n in yaw_names], axis=1), target, yaw_names)
        kept = [n for n in ("m33_kgm2", "d_rr_nms2") if n not in fit]
        notes = [f"kept at base (fit was not physical): {', '.join(kept)}"] if kept else []
        if speed_std < MIN_SPEED_SPREAD_MPS:
            notes.append(f"turns at one speed (std {speed_std:.3f} < {MIN_SPEED_SPREAD_MPS} m/s): d_ruu kept")
        yaw.note = "; ".join(notes)
        values.update(fit)
    else:
        yaw = RowFit(
            [],
            float("nan"),
            float("nan"),
            int(ok.sum()),
            f"no turns (course-rate std {rate_std:.4f} < {MIN_RATE_SPREAD_RADPS} rad/s): yaw kept",
        )
    return Calibration(
        params=OtterParams(**values),
        surge=surge,
        yaw=yaw,
        speed_std_mps=speed_std,
        rate_std_radps=rate_std,
        duration_s=float(t[-1] - t[0]),
        rejected=dict(twin.rejections),
    )
