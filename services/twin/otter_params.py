"""Otter parameters (DESIGN 3.3, Fossen's published Otter model), loadable from TOML.

``OtterParams`` is what the twin's `otter` model uses (surge and yaw rows, thrust law, shaft
lag, and what calibration learns), a plain msgspec Struct, so a hull file is validated when it
is read (the simulator's plant adds the sway dynamics: services/sim/otter_plant.py).
"""

import math
import tomllib

import msgspec


class OtterParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    m11_kg: float = 85.5  # surge mass incl. added mass (55 kg hull + 25 kg payload)
    m33_kgm2: float = 42.65  # yaw inertia incl. added inertia
    d_u_nspm: float = 77.55  # linear surge damping, N s/m
    d_r_nms: float = 42.65  # linear yaw damping, N m s
    d_rr_nms2: float = 426.5  # quadratic yaw damping (10 x linear), N m s^2
    # yaw damping that grows with the speed squared: a turning hull sways, and its Munk moment
    # (m22 - m11) u v, with the sway v ~ u r, is a damping ~ u^2 r (negative: it destabilises);
    # learned when the log spans speeds and turns, 0 on the book hull (which has no sway)
    d_ruu_ns3pm: float = 0.0
    lever_m: float = 0.395  # propeller lever arm from the centre line
    k_fwd: float = 0.01108  # thrust coefficient, N / (rad/s)^2, forward
    k_rev: float = 0.006445  # reverse
    n_max_radps: float = 104.0  # shaft speed limit (~993 rpm)
    shaft_tau_s: float = 0.1  # first-order shaft-speed lag
    surge_bias_n: float = 0.0  # constant surge force the hull needs beyond the drag law (learned)
    d_uu_ns2pm2: float = 0.0  # quadratic surge damping (learned when the log spans speeds)
    # the speeds (over ground) the hull was learned at; the book hull claims every speed
    u_min_mps: float = 0.0
    u_max_mps: float = math.inf

    def __post_init__(self) -> None:
        for name in ("m11_kg", "m33_kgm2", "d_u_nspm", "lever_m", "k_fwd", "k_rev", "n_max_radps", "shaft_tau_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        for name in ("d_r_nms", "d_rr_nms2", "d_ruu_ns3pm", "surge_bias_n"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")
        if not math.isfinite(self.d_uu_ns2pm2) or self.d_uu_ns2pm2 < 0.0 or self.d_rr_nms2 < 0.0:
            raise ValueError("quadratic dampings must be finite and >= 0")  # d_r may be < 0 (see calibration)
        if not (0.0 <= self.u_min_mps < self.u_max_mps) or math.isnan(self.u_max_mps):
            raise ValueError(f"learned speed range must be 0 <= min < max, got [{self.u_min_mps}, {self.u_max_mps}]")


def params_from_toml(text: str, kind: type = OtterParams):
    """Parameters from TOML text; unknown keys and wrong types are errors that name the key."""
    try:
        return msgspec.convert(tomllib.loads(text), kind)
    except (tomllib.TOMLDecodeError, msgspec.ValidationError) as error:
        raise ValueError(f"hull parameters: {error}") from None


def params_to_toml(params: OtterParams, header: str = "") -> str:
    """TOML text of a flat parameter Struct (a comment header first, one key per line)."""
    lines = [f"# {line}" for line in header.splitlines()]
    lines += [f"{name} = {getattr(params, name)!r}" for name in params.__struct_fields__]
    return "\n".join(lines) + "\n"
