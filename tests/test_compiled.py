"""The compiled AEKF step (services.twin.compiled) against the traced program it is made of,
step by step from the same state, and its cache across processes."""

import json
import subprocess
import sys

import numpy as np
import pytest

from services.twin.aekf import AekfBank
from services.twin.models import MODELS
from services.twin.twin import TUNING
from tests.test_aekf import random_run


def vector_step(bank: AekfBank, slots, y, extra, u, dt) -> tuple:
    """The same step through ``Program.vector`` (numpy, a line over all vessels), on a copy of
    the buffer: (the buffer after it, the program's outputs)."""
    buf = bank._buf.copy()
    columns = [*buf[bank._in_rows][:, slots], *y.T, *extra.T, *u.T, dt]
    with np.errstate(all="ignore"):
        out = bank.program.vector(*columns)
    for row, value in zip(bank._out_rows, out[bank._state]):
        buf[row, slots] = value
    return buf, out


def rows(out, where, k: int) -> np.ndarray:
    """(k, entries) of a named output, entries folded to a number broadcast."""
    values = out[where] if isinstance(where, slice) else [out[where]]
    return np.stack([np.broadcast_to(np.asarray(v, dtype=float), (k,)) for v in values], axis=1)


def assert_close(ours: np.ndarray, theirs: np.ndarray) -> None:
    """Equal but for rounding, entry by entry (rows: one quantity for every vessel). The same
    operations run in the same order, but libm's cos, sin and exp may round the last bit
    otherwise than numpy's, and a step carries that on: through a cancellation an entry near
    zero keeps it relative to its row, not to itself."""
    scale = np.abs(theirs).max(axis=1, keepdims=True)
    assert (np.abs(ours - theirs) <= 1e-12 * (np.abs(theirs) + scale)).all(), np.abs(ours - theirs).max()


@pytest.mark.parametrize("model_name", sorted(MODELS))
def test_the_compiled_step_equals_the_traced_program_to_the_last_bits(model_name):
    model, rng = MODELS[model_name](), np.random.default_rng(3)
    bank = AekfBank(model, TUNING[model_name], capacity=64)
    vessels = 40
    ys, us, dts = random_run(rng, 60, vessels, u_mean=300.0 if model_name == "otter" else 0.0, u_std=(80.0, 60.0))
    for v in range(vessels):
        bank.add(ys[0, v])
    compared = 0
    for k in range(60):
        slots = np.sort(rng.choice(vessels, size=rng.integers(1, vessels), replace=False))  # scattered slots
        extra = np.where(rng.random((len(slots), 4)) < 0.2, 1e4, 0.0)
        y, u, dt = ys[k + 1, slots], us[k, slots], dts[k, slots]
        expected_buf, out = vector_step(bank, slots, y, extra, u, dt)
        result = bank.step(slots, y, u, dt, extra)
        assert not result.reset.any()
        assert_close(bank._buf, expected_buf)
        outputs, n = bank.program.outputs, len(slots)
        assert_close(result.innovation.T, rows(out, outputs["innovation"], n).T)
        np.testing.assert_array_equal(result.excited, rows(out, outputs["excited"], n) != 0.0)
        np.testing.assert_array_equal(result.frozen, rows(out, outputs["frozen"], n)[:, 0] != 0.0)
        compared += int(result.excited.sum())
    assert compared > 0  # the run reached excited steps, not only frozen ones


def test_a_vessel_gone_non_finite_is_reset_unjudged_and_the_others_step_on():
    bank = AekfBank(MODELS["otter"](), TUNING["otter"], capacity=4)
    slots = np.array([bank.add([0.0, 0.0, 1.5, 0.2]) for _ in range(3)])
    bank.theta[slots] = 0.1
    y = np.array([[0.3, 0.2, 1.5, 0.2], [np.nan, 0.2, 1.5, 0.2], [0.3, 0.2, 1.5, 0.2]])
    u = np.full((3, 2), 200.0)
    before = bank.x[slots[2]].copy()
    result = bank.step(slots, y, u, np.full(3, 0.2))
    assert result.reset.tolist() == [False, True, False]
    assert np.isnan(result.innovation[1]).all() and not result.excited[1].any() and result.frozen[1]
    assert np.isfinite(bank._buf[:, slots[1]]).all() and bank.theta[slots[1]].tolist() == [0.0, 0.0]  # started over
    assert np.isfinite(result.innovation[[0, 2]]).all() and not np.array_equal(bank.x[slots[2]], before)


STEP_ONCE = """
import json, numpy as np
from services.twin.aekf import AekfBank
from services.twin.models import MODELS
from services.twin.twin import TUNING
bank = AekfBank(MODELS["kinematic"](), TUNING["kinematic"], capacity=1)
slot = bank.add([0.0, 0.0, 1.5, 0.2])
bank.step([slot], [[0.1, 0.0, 1.5, 0.2]], [[0.0, 0.0]], [0.2])
print(json.dumps(dict(bank._kernel.stats.cache_hits) and 1 or 0))
"""


def test_a_second_process_takes_the_compiled_step_from_the_cache(tmp_path):
    def run() -> int:
        env = {"PROPWATCH_CACHE": str(tmp_path), "PATH": "/usr/bin:/bin"}
        done = subprocess.run([sys.executable, "-c", STEP_ONCE], env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        return json.loads(done.stdout)

    assert run() == 0  # compiled, and its source and machine code written
    sources = list((tmp_path / "kernels").glob("aekf_*.py"))
    assert len(sources) == 1 and list(tmp_path.glob("numba-*/**/aekf_*.nbi"))  # numba's index of it
    assert run() == 1  # read back, not compiled again
