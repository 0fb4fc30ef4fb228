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
            port, stbd = (rpm[i, 0], rpm[i, 1]) if command_given[i] else (0.0, 0.0)
            if not (math.isfinite(port) and math.isfinite(stbd)):
                code = 9
            elif max(abs(port), abs(stbd)) > MAX_RPM or (
                command_given[i] and (abs(rpm_meas[i, 0]) > MAX_RPM or abs(rpm_meas[i, 1]) > MAX_RPM)
            ):
                code = 10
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
    (0: accepted): its commanded speeds finite; those and any measured ones (NaN where not
    measured: a NaN compares false) within MAX_RPM; its time finite and at most
    MAX_COMMAND_LEAD_S after its vessel's newest fix (``t_last``, NaN before the first: anything
    goes)."""
    for i in range(slots.shape[0]):
        beyond = False
        for side in range(2):
            beyond = beyond or abs(rpm[i, side]) > MAX_RPM or abs(rpm_meas[i, side]) > MAX_RPM
        if not (math.isfinite(rpm[i, 0]) and math.isfinite(rpm[i, 1])):
            codes[i] = 1
        elif beyond:
            codes[i] = 2
        elif not math.isfinite(t_s[i]) or t_s[i] > t_last[slots[i]] + MAX_COMMAND_LEAD_S:
            codes[i] = 3
        else:
            codes[i] = 0
