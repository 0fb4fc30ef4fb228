"""From theta to propellers (DESIGN 3.5), and the split into common and one-sided loss.

- ``otter``: theta already is (port, stbd).
- ``kinematic`` (GNSS only, the paper's mapping): the surge and yaw rows of the Otter model give
  the force and moment that the motion u = (a, r) needs (inverse dynamics) and that the
  fault-corrected motion ((1 - theta_a) a, (1 - theta_r) r) needs; allocated to the two
  propellers, per side loss = clip(1 - T_faulty / T_true, 0, 1). A side whose T_true is near
  zero says nothing about its propeller and is reported as not excited. The yaw row leaves out
  m33 r': r' would come from differencing a COG-derived rate at GNSS rate, whose noise
  (~0.1 rad/s^2 at 5 Hz, 1 deg COG) dwarfs the term itself in a turn (~0.003 rad/s^2).
- A loss on both sides alike is not a propeller fault (fouling, payload, a head current look the
  same): ``propulsion_efficiency`` is the common part, min(port, stbd), and ``propeller_loss``
  is each side's loss above it.
"""

from typing import NamedTuple

import numpy as np

from services.twin.otter_params import OtterParams
from services.twin.straightline import SCALAR
from services.twin.thrust import allocate

MIN_SIDE_THRUST_N = 5.0  # below this T_true, a ratio of thrusts is noise


def _side_thrusts(a, r, speed, hull: OtterParams):
    surge = hull.m11_kg * a + hull.d_u_nspm * speed + hull.d_uu_ns2pm2 * np.abs(speed) * speed - hull.surge_bias_n
    yaw = (hull.d_r_nms + hull.d_ruu_ns3pm * speed * speed) * r + hull.d_rr_nms2 * np.abs(r) * r
    return allocate(surge, yaw, hull.lever_m)


def kinematic_side_losses(theta_a, theta_r, a, r, speed, hull: OtterParams = OtterParams()):
    """(port loss, stbd loss, port excited, stbd excited) from the kinematic model's faults."""
    true_p, true_s = _side_thrusts(a, r, speed, hull)
    faulty_p, faulty_s = _side_thrusts((1 - theta_a) * a, (1 - theta_r) * r, speed, hull)
    out = []
    for true, faulty in ((true_p, faulty_p), (true_s, faulty_s)):
        seen = np.abs(true) >= MIN_SIDE_THRUST_N
        ratio = np.divide(faulty, true, out=np.ones_like(np.asarray(true, dtype=float)), where=seen)
        out.append((np.clip(1.0 - ratio, 0.0, 1.0), seen))
    (port, port_seen), (stbd, stbd_seen) = out
    return port, stbd, port_seen, stbd_seen


class LossSplit(NamedTuple):  # not a frozen dataclass: made once an estimate, at a third of its cost
    common: float  # propulsion_efficiency loss (or a column of them)
    port: float  # propeller_loss, one-sided part
    stbd: float


def split_losses(port_loss: float, stbd_loss: float, xp=SCALAR) -> LossSplit:
    """Port-only 0.3 -> common 0, port 0.3; both 0.2 -> common 0.2, one-sided 0 (losses clipped
    to [0, 1] first: an estimate below 0 is noise, not extra thrust). On arrays with ``VECTOR``."""
    port, stbd = xp.clip(port_loss, 0.0, 1.0), xp.clip(stbd_loss, 0.0, 1.0)
    common = xp.where(stbd < port, stbd, port)  # min(port, stbd), NaN as min takes it
    return LossSplit(common, port - common, stbd - common)
