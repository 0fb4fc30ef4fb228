"""Each fix's first failing check, as a compiled loop (numba) over a batch (DESIGN, bad input).

A fix is checked alone (finite, position, speed and course in range, supplied inputs finite),
then against its vessel's clock (a repeated or older time is refused, but
``CLOCK_RESTART_AFTER`` older ones in a row restart the clock: one bogus future fix, or a
receiver clock reset, must not lock the vessel out), then its command. The code is 1 + the
index of the reason in ``FIX_REASONS``, 0 for an accepted fix.
"""

import math

import numba

FIX_REASONS = (
    "non_finite",
    "lat_out_of_range",
    "lon_out_of_range",
    "sog_out_of_range",
    "cog_out_of_range",
    "bad_inputs",
    "repeated_timestamp",
    "out_of_order",
    "bad_command",
    "command_out_of_range",
    "no_command",
)
COMMAND_REASONS = ("bad_command", "command_out_of_range", "command_time_ahead")
MAX_COMMAND_LEAD_S = 60.0  # a command dated further ahead of the newest fix is garbage
MAX_SOG_MPS = 30.0
MAX_RPM = 3000.0  # a command beyond this is garbage, not a fast motor (the Otter saturates ~993)
CLOCK_RESTART_AFTER = 25  # fixes in a row older than the last: the clock moved back, start over
# No receiver resolves time finer than this; closer fixes are one instant (and a gap near 1e-154
# s would underflow the inputs' backward difference, which divides by the gap squared).
MIN_FIX_GAP_S = 1e-6


@numba.njit(cache=True)
def fix_codes(
    slots,
    fix,
    inputs_given,
    inputs,
    command_given,
    rpm,
    rpm_meas,
    needs_command,
    commanded,
    t_last,
    behind,
    codes,
    restart,
    dt,
):
    """Per row i in order (vessel ``slots[i]``, which may have several; ``fix[i]`` = t_s, lat,
    lon, sog, cog; ``rpm_meas[i]`` its command's measured shaft speeds, NaN where not): ``codes[i]``,
    ``restart[i]`` where this fix restarts its vessel's clock, and
    for an accepted fix ``dt[i]``, the time since its vessel's last (NaN after none or a
    restart), the fix then being its vessel's last (``t_last``). Counts each vessel's fixes
    older than its last in a row (``behind``); ``needs_command``: a fix without a command in
    force (``commanded``, which an accepted fix's own command sets) is refused (the otter
    model)."""
    for i in range(slots.shape[0]):
        s = slots[i]
        t, lat, lon, sog, cog = fix[i, 0], fix[i, 1], fix[i, 2], fix[i, 3], fix[i, 4]
        restart[i] = False
        code = 0
        if not (
            math.isfinite(t) and math.isfinite(lat) and math.isfinite(lon) and math.isfinite(sog) and math.isfinite(cog)
        ):
            code = 1
        elif abs(lat) >= 90.0:  # no tangent frame at a pole (and no Otter sails there)
            code = 2
        elif abs(lon) > 180.0:
            code = 3
        elif not (sog >= 0.0 and sog <= MAX_SOG_MPS):
            code = 4
        elif not (cog >= 0.0 and cog <= 360.0):
            code = 5
        elif inputs_given[i] and not (math.isfinite(inputs[i, 0]) and math.isfinite(inputs[i, 1])):
            code = 6
        else:
            gap = t - t_last[s]  # nan before a vessel's first fix: no clock check fails
            if gap >= 0.0 and gap < MIN_FIX_GAP_S:
                code = 7
            elif gap < 0.0:
                behind[s] += 1
                if behind[s] >= CLOCK_RESTART_AFTER:
                    restart[i], behind[s] = True, 0  # an event, not a refusal: this fix is taken
                else:
                    code = 8
            else:
                behind[s] = 0
        if code == 0:
            speeds = _speeds_code(rpm, rpm_meas, i) if command_given[i] else 0
            if speeds:
                code = 8 + speeds  # bad_command, command_out_of_range
            elif needs_command and not command_given[i] and not commanded[s]:
                code = 11
        codes[i] = code
        if code == 0:
            dt[i] = math.nan if restart[i] else t - t_last[s]
            t_last[s] = t
            if command_given[i]:
                commanded[s] = True


@numba.njit(cache=True)
def command_codes(slots, t_s, rpm, rpm_meas, t_last, codes):
    """Each command's first failing check, 1 + the index of the reason in ``COMMAND_REASONS``
    (0: accepted): its shaft speeds (``_speeds_code``); its time finite and at most
    MAX_COMMAND_LEAD_S after its vessel's newest fix (``t_last``, NaN before the first: anything
    goes)."""
    for i in range(slots.shape[0]):
        speeds = _speeds_code(rpm, rpm_meas, i)
        if speeds:
            codes[i] = speeds
        elif not math.isfinite(t_s[i]) or t_s[i] > t_last[slots[i]] + MAX_COMMAND_LEAD_S:
            codes[i] = 3
        else:
            codes[i] = 0


@numba.njit(cache=True, inline="always")
def _speeds_code(rpm, rpm_meas, i):
    """Row i's command, as a fix's and a command message's checks both judge it: 1 when a
    commanded speed is not finite, 2 when it or a measured one (NaN where not measured: a NaN
    compares false) is beyond MAX_RPM, else 0."""
    if not (math.isfinite(rpm[i, 0]) and math.isfinite(rpm[i, 1])):
        return 1
    for side in range(2):
        if abs(rpm[i, side]) > MAX_RPM or abs(rpm_meas[i, side]) > MAX_RPM:
            return 2
    return 0
