"""The installed ``propwatch`` command, run as a user runs it."""

import csv
import io
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.cli import main
from services.sim.papersim import run_paper_sim
from services.twin.aekf import AekfConfig
from services.twin.models import MODELS

PROPWATCH = shutil.which("propwatch") or str(Path(sys.executable).parent / "propwatch")


def run(*args):
    return subprocess.run([PROPWATCH, *args], capture_output=True, text=True, timeout=120)


def test_paper_sim_csv_is_every_filter_step():
    done = run("reproduce", "paper-sim", "--ordering", "paper", "--no-guard", "--csv", "--duration", "9")
    assert done.returncode == 0, done.stderr
    rows = list(csv.DictReader(io.StringIO(done.stdout)))
    assert list(rows[0]) == ["t_s", "theta_a", "theta_r", "theta_a_true", "theta_r_true"]
    assert len(rows) == 9000
    expected = run_paper_sim(AekfConfig(ordering="paper", guard=False), duration_s=9.0)
    np.testing.assert_allclose([float(r["t_s"]) for r in rows], expected.t_s, atol=1e-9)
    np.testing.assert_allclose([float(r["theta_r"]) for r in rows], expected.theta[:, 1], rtol=1e-8, atol=1e-12)
    assert rows[5001]["theta_a_true"] == "0.5" and rows[5000]["theta_a_true"] == "0"


def test_paper_sim_summary_says_when_each_fault_was_found():
    done = run("reproduce", "paper-sim")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("paper-sim: ordering=predictive adapt=0.999 lambda=0.995 guard=on")
    assert any(line.startswith("theta_a: first within 0.05 at t = 8.0") for line in lines)
    assert any(line.startswith("theta_r: first within 0.05 at t = 8.0") for line in lines)


@pytest.mark.parametrize("args", [("--lam", "1.5"), ("--dt", "-1")])
def test_bad_options_exit_2_with_a_message(args):
    done = run("reproduce", "paper-sim", *args)
    assert done.returncode == 2
    assert done.stderr.startswith("propwatch: error:")


@pytest.mark.parametrize("model_name", sorted(MODELS))
def test_program_prints_the_traced_step_of_a_model(model_name, capsys):
    assert main(["program", "--model", model_name]) == 0
    text = capsys.readouterr().out
    model = MODELS[model_name]()
    legend = [line for line in text.splitlines() if line.startswith("#")]
    signature = next(line for line in text.splitlines() if line.startswith("def "))
    assert signature.startswith(f"def aekf_{model_name}(x_{model.state_names[0]}, ")
    for i, name in enumerate(model.state_names):  # the states, by name and index
        assert f"{i} {name}" in " ".join(legend) and f"x_{name}" in signature
    assert all(f"y_{name}" in signature for name in model.state_names[: model.n_measured])
    assert all(f"u_{name}" in signature for name in model.input_names) and signature.endswith(", dt):")
    # the recursion's structure: Cholesky factors of Sig (m x m) and J = S^-1 (p x p), the
    # eigenvalues of the step's information and lambda^1/2 of this step's lambda (per 0.2 s at
    # the twin's tuning; the default is per step, a folded number), one cos and one sin of the
    # course (f and F share them), the course wrapped in ytil and in xhat
    m, p = model.n_measured, len(model.theta_names)
    assert text.count("sqrt(") == m + p + 2
    assert text.count("cos(x_course_rad)") == 1 and text.count("sin(x_course_rad)") == 1
    assert text.count("floor(") == 2
    returned = text[text.index("    return {") :]
    for name in ("x", "P", "theta", "J", "Ups", "excitation", "innovation", "excited", "frozen", "finite"):
        assert f"'{name}': " in returned
    assert "'Q': " not in returned  # the twin's tuning adapts no noise: Q and R are only read
    assert main(["program", "--model", model_name, "--tuning", "paper"]) == 0
    assert "'Q': " in capsys.readouterr().out  # the paper's does (a = 0.999)
