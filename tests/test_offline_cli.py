"""`propwatch simulate`, `calibrate` and `analyze`, run as a user runs them."""

import csv
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from services.analysis.analyze import TRACE_COLUMNS
from services.cli import build_parser
from services.offline import sim_config
from services.sim.receiver import RECEIVERS
from services.sim.scenarios import lawnmower_path
from services.sim.sea import SEA_STATES
from services.sim.simulator import LOG_COLUMNS
from services.twin.otter_params import OtterParams, params_from_toml

PROPWATCH = shutil.which("propwatch") or str(Path(sys.executable).parent / "propwatch")
NMEA_LOGS = sorted((Path(__file__).parent / "data" / "nmea").glob("*.log"))


def propwatch(*args, cwd=None):
    return subprocess.run([PROPWATCH, *map(str, args)], capture_output=True, text=True, timeout=300, cwd=cwd)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A faulty straight run and a healthy commissioning s-turn, both written by `simulate`."""
    d = tmp_path_factory.mktemp("logs")
    faulty = propwatch(
        "simulate",
        "--scenario",
        "straight",
        "--duration",
        "150",
        "--fault",
        "port:0.3@60",
        "--seed",
        "3",
        "--out",
        d / "faulty.csv",
    )
    healthy = propwatch(
        "simulate", "--scenario", "s-turn", "--duration", "300", "--seed", "9", "--out", d / "commissioning.csv"
    )
    assert faulty.returncode == 0 and healthy.returncode == 0, faulty.stderr + healthy.stderr
    return d


def test_simulate_writes_the_log_format_analyze_reads(logs):
    with open(logs / "faulty.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == LOG_COLUMNS
    assert len(rows) == 750
    assert float(rows[-1]["port_loss_true"]) == pytest.approx(0.3) and float(rows[0]["port_loss_true"]) == 0.0


def test_analyze_json_reports_the_port_loss_and_its_alert(logs):
    done = propwatch("analyze", logs / "faulty.csv", "--json", "--vessel", "otter-7", "--trace", logs / "trace.csv")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["vessel"] == "otter-7" and report["model"] == "otter"
    assert report["duration_s"] == pytest.approx(149.8, abs=0.01)
    assert report["sides"]["port"]["loss_final"] == pytest.approx(0.3, abs=0.05)
    assert abs(report["sides"]["stbd"]["loss_final"]) < 0.08
    assert set(report["sides"]["port"]) == {
        "loss_final",
        "loss_max",
        "judged_share",
        "raw_loss_max",
        "excitation_final",
    }
    port_alerts = [a for a in report["alerts"] if a["side"] == "port"]
    assert port_alerts and port_alerts[0]["kind"] == "propeller_loss" and port_alerts[0]["level"] == "warning"
    assert not [a for a in report["alerts"] if a["side"] == "stbd"]
    assert report["fixes"] == {"read": 750, "used": 750, "rejected": {}}
    with open(logs / "trace.csv") as f:
        trace = list(csv.DictReader(f))
    assert tuple(trace[0]) == TRACE_COLUMNS and len(trace) == 750


def test_calibrate_then_analyze_with_the_learned_hull(logs):
    done = propwatch("calibrate", logs / "commissioning.csv", "--from", "10", "--out", logs / "hull.toml")
    assert done.returncode == 0, done.stderr
    assert "yaw: fitted m33_kgm2, d_r_nms, d_rr_nms2" in done.stdout
    hull = params_from_toml((logs / "hull.toml").read_text())
    assert hull != OtterParams() and hull.m33_kgm2 > 0
    analyzed = propwatch("analyze", logs / "faulty.csv", "--params", logs / "hull.toml")
    assert analyzed.returncode == 0, analyzed.stderr
    port = re.search(r"^port : judged loss ([+-]\d\.\d{3})", analyzed.stdout, re.M)
    stbd = re.search(r"^stbd : judged loss ([+-]\d\.\d{3})", analyzed.stdout, re.M)
    assert port and abs(float(port[1]) - 0.30) <= 0.05, (
        analyzed.stdout
    )  # the 30 % fault, as tight as the twin's own tests
    assert stbd and abs(float(stbd[1])) <= 0.08, analyzed.stdout
    assert "alert: warning propeller_loss port" in analyzed.stdout and "propeller_loss stbd" not in analyzed.stdout


def test_calibrate_on_a_straight_leg_says_it_cannot_fit_yaw(logs):
    done = propwatch("calibrate", logs / "faulty.csv", "--to", "55", "--out", logs / "straight-hull.toml")
    assert done.returncode == 0, done.stderr
    assert "yaw: fitted nothing" in done.stdout and "no turns" in done.stdout
    assert params_from_toml((logs / "straight-hull.toml").read_text()).m33_kgm2 == OtterParams().m33_kgm2


@pytest.mark.parametrize("log", NMEA_LOGS, ids=lambda p: p.name)
def test_analyze_reads_every_real_receiver_log(log):
    done = propwatch("analyze", log, "--json")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["model"] == "kinematic"  # NMEA has no propulsion commands
    assert report["fixes"]["used"] > 0 and report["fixes"]["read"] >= report["fixes"]["used"]
    assert all(isinstance(n, int) and n > 0 for n in report["fixes"]["rejected"].values())


def test_analyze_counts_what_a_receiver_got_wrong():
    done = propwatch("analyze", Path(__file__).parent / "data" / "nmea" / "bt451.log")
    assert done.returncode == 0, done.stderr
    assert "out_of_order" in done.stdout  # the spliced segment that goes back in time


def test_a_file_without_a_usable_fix_exits_2(tmp_path):
    junk = tmp_path / "junk.nmea"
    junk.write_bytes(b"$GPRMC,garbage*00\r\n\x00\x01\x02 not nmea at all\n")
    done = propwatch("analyze", junk)
    assert done.returncode == 2
    assert done.stderr.startswith("propwatch: error:") and "junk.nmea" in done.stderr


def test_learning_needs_commands():
    done = propwatch("analyze", NMEA_LOGS[0], "--learn", "60")
    assert done.returncode == 2 and "--learn needs the otter model" in done.stderr


def test_a_bad_fault_spec_is_refused(tmp_path):
    done = propwatch("simulate", "--fault", "port:lots@60", "--out", tmp_path / "x.csv")
    assert done.returncode == 2 and "fault" in done.stderr


def test_simulate_flags_for_the_sea_the_receiver_and_the_legs():
    """--sea, --receiver and --leg-speeds reach the SimConfig; a receiver flag given overrides
    its field of the preset, one not given leaves the preset's."""
    args = build_parser().parse_args(
        "simulate --scenario lawnmower --sea rough --receiver typical --rate 2 --leg-speeds 1.5,0.8"
        " --fault both:ramp:0.25@60-1860 --out x.csv".split()
    )
    config = sim_config(args)
    assert config.waypoints == lawnmower_path() and config.leg_speeds_mps == (1.5, 0.8)
    assert config.sea == SEA_STATES["rough"] and config.faults[0].side == "both"
    assert config.gnss.rate_hz == 2.0 and config.gnss.latency_s == RECEIVERS["typical"].latency_s
    assert config.gnss.position_sigma_m == RECEIVERS["typical"].position_sigma_m
    default = sim_config(build_parser().parse_args(["simulate", "--out", "x.csv"]))
    assert default.gnss == RECEIVERS["ideal"] and default.sea == SEA_STATES["calm"] and default.leg_speeds_mps == ()
    assert (
        sim_config(build_parser().parse_args("simulate --pos-sigma 2.5 --out x.csv".split())).gnss.position_sigma_m
        == 2.5
    )
    with pytest.raises(SystemExit):
        build_parser().parse_args("simulate --leg-speeds 1.5,-1 --out x.csv".split())
