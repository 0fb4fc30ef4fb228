"""`propwatch analyze` of many logs as one batched fleet: the same report per log as alone,
clocks days apart, directories, JSON Lines, the single-log flags, the progress bar (on a
terminal only), and the judging shortcut against the rule itself."""

import csv
import json
import os
import pty
import select
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import msgspec
import numpy as np
import pytest

from services.alerting.rule import AlertTracker, default_rules, judge_estimate
from services.analysis.batch import LogColumns
from services.analysis.progress import Progress
from services.logs.records import LogFix
from services.offline import analyze_logs, log_paths, read_logs
from services.profile import load_profile
from services.sim.scenarios import parse_fault, s_turn_path
from services.sim.simulator import LOG_COLUMNS, SimConfig, simulate_fleet
from services.twin.otter_params import OtterParams

PROPWATCH = shutil.which("propwatch") or str(Path(sys.executable).parent / "propwatch")
DAYS_S = 3 * 86400.0
FIX_COLUMNS = ("t_s", "lat_deg", "lon_deg", "sog_mps", "cog_deg")


def propwatch(*args, **kwargs):
    return subprocess.run([PROPWATCH, *map(str, args)], capture_output=True, text=True, timeout=300, **kwargs)


def _write(path: Path, log: dict, columns) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        writer.writerows(zip(*(log[c].tolist() for c in columns)))


@pytest.fixture(scope="module")
def logdir(tmp_path_factory):
    """Four logs of 150 s in a directory: a port fault, a healthy run whose clock is three days
    later, a dead starboard propeller, and a GNSS-only log (no commands: the kinematic twin);
    and a file that is no log."""
    d = tmp_path_factory.mktemp("fleet")
    faults = ["port:0.3@30", "", "stbd:dead@40", "both:0.2@20"]
    configs = [
        SimConfig(waypoints=s_turn_path(), duration_s=150.0, faults=[parse_fault(f)] if f else [], seed=i)
        for i, f in enumerate(faults)
    ]
    a, b, c, gnss = simulate_fleet(configs)
    b["t_s"] = b["t_s"] + DAYS_S
    _write(d / "a-port.csv", a, LOG_COLUMNS)
    _write(d / "b-later.csv", b, LOG_COLUMNS)
    _write(d / "c-stbd.csv", c, LOG_COLUMNS)
    _write(d / "d-gnss.csv", gnss, FIX_COLUMNS)
    (d / "README.md").write_text("not a log\n")
    return d


def _rounded(sides: dict) -> dict:
    return {s: {k: v if v is None else round(v, 9) for k, v in d.items()} for s, d in sides.items()}


def _key(alert) -> tuple:
    return (alert.alert_id, alert.state, alert.t_s, alert.since_s, alert.threshold)


def _analyzed(paths, learn_s=0.0):
    logs = read_logs(paths, load_profile(None))
    analyze_logs(logs, "auto", OtterParams(), learn_s)
    return logs


@pytest.mark.parametrize("learn_s", [0.0, 40.0])
def test_a_log_alone_and_among_three_others_gives_the_same_report(logdir, learn_s):
    paths = log_paths([logdir])
    batch = _analyzed(paths, learn_s)
    for path, among in zip(paths, batch):
        (alone,) = _analyzed([path], learn_s)
        if alone.error is not None:  # --learn on the GNSS-only log: refused alike
            assert among.error == alone.error and "--learn needs the otter model" in alone.error
            continue
        a, b = alone.result, among.result
        assert b.model == a.model and b.fixes_used == a.fixes_used and b.rejected == a.rejected
        assert np.array_equal(b.run.t_s, a.run.t_s)
        # the same fixes in the same order through the same twin: alone a vessel steps on the
        # filter's scalar program, in a batch on its vector one; with a learned hull the two
        # differ in the last bits (1e-17), nothing a report shows
        assert np.allclose(b.run.loss, a.run.loss, rtol=0.0, atol=1e-12)
        assert _rounded(b.sides) == _rounded(a.sides)
        assert [_key(t) for t in b.transitions] == [_key(t) for t in a.transitions]
        assert np.allclose([t.value for t in b.transitions], [t.value for t in a.transitions], rtol=0, atol=1e-12)
    models = {log.path.name: log.result.model for log in batch if log.result}
    assert models["a-port.csv"] == "otter" and models.get("d-gnss.csv", "kinematic") == "kinematic"
    port = next(log.result for log in batch if log.path.name == "a-port.csv")
    assert [a["side"] for a in port.alerts] == ["port"]  # the fault, found in the batch


def test_a_directory_means_its_log_files_sorted(logdir, tmp_path):
    assert [p.name for p in log_paths([logdir])] == ["a-port.csv", "b-later.csv", "c-stbd.csv", "d-gnss.csv"]
    assert [p.name for p in log_paths([logdir / "c-stbd.csv", logdir])][:2] == ["c-stbd.csv", "a-port.csv"]
    with pytest.raises(ValueError, match="no log file"):
        log_paths([tmp_path])


def test_the_cli_prints_one_json_line_per_log_as_alone(logdir):
    done = propwatch("analyze", logdir, "--json")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert len(lines) == 4 and done.stderr == ""  # piped: no progress
    reports = [json.loads(line) for line in lines]
    assert [Path(r["log"]).name for r in reports] == ["a-port.csv", "b-later.csv", "c-stbd.csv", "d-gnss.csv"]
    alone = json.loads(propwatch("analyze", logdir / "c-stbd.csv", "--json").stdout)
    assert reports[2] == alone
    stbd = [a for a in alone["alerts"] if a["side"] == "stbd"]
    assert {a["level"] for a in stbd} == {"warning", "critical"}


def test_text_reports_one_after_the_other_and_a_bad_log_among_them(logdir, tmp_path):
    junk = tmp_path / "junk.nmea"
    junk.write_bytes(b"$GPRMC,garbage*00\r\n")
    done = propwatch("analyze", logdir / "a-port.csv", junk, logdir / "d-gnss.csv")
    assert done.returncode == 2  # the good logs reported, the bad one said
    assert "junk.nmea" in done.stderr and done.stderr.startswith("propwatch: error:")
    heads = [line for line in done.stdout.splitlines() if line.startswith(("a-port:", "d-gnss:"))]
    assert len(heads) == 2 and "model otter" in heads[0] and "model kinematic" in heads[1]


@pytest.mark.parametrize("flag", [["--trace", "t.csv"], ["--rrd", "t.rrd"], ["--vessel", "x"]])
def test_single_log_flags_refuse_many_logs(logdir, flag, tmp_path):
    done = propwatch("analyze", logdir, *flag, cwd=tmp_path)
    assert done.returncode == 2 and f"{flag[0]} needs a single log" in done.stderr
    assert not (tmp_path / flag[1]).exists()


def _on_a_terminal(*args) -> tuple[int, str, str]:
    """Run propwatch with stderr on a pseudo-terminal; (returncode, stdout, what the terminal got)."""
    master, slave = pty.openpty()
    proc = subprocess.Popen([PROPWATCH, *map(str, args)], stdout=subprocess.PIPE, stderr=slave, text=True)
    os.close(slave)
    got = b""
    while True:
        ready, _, _ = select.select([master], [], [], 0.1)
        if ready:
            try:
                chunk = os.read(master, 4096)
            except OSError:  # the other end closed
                break
            if not chunk:
                break
            got += chunk
        elif proc.poll() is not None:
            break
    out = proc.stdout.read()
    proc.wait(timeout=60)
    os.close(master)
    return proc.returncode, out, got.decode(errors="replace")


def test_progress_on_a_terminal_and_silent_with_json(logdir):
    code, out, terminal = _on_a_terminal("analyze", logdir)
    assert code == 0 and out.count("fixes: 750 read") == 4
    assert "\r[" in terminal and "fixes/s" in terminal and "/3000 fixes" in terminal
    code, out, terminal = _on_a_terminal("analyze", logdir, "--json")
    assert code == 0 and len(out.splitlines()) == 4 and terminal == ""


def test_progress_is_silent_on_a_pipe(tmp_path):
    with open(tmp_path / "err", "w") as stream:
        bar = Progress(100, stream=stream, interval_s=0.0)
        bar(50)
        bar.close()
    assert (tmp_path / "err").read_text() == ""
    lines = []
    bar = Progress(100, stream=type("S", (), {"write": lines.append, "flush": lambda s: None})(), enabled=True)
    bar.interval_s = 0.0
    bar(100)
    bar.close()
    assert lines[0].startswith("\r[") and "100/100 fixes" in lines[0] and lines[-1] == "\n"


def test_the_judging_shortcut_makes_the_alerts_the_rule_makes(logdir):
    """Every estimate of the trace through judge_estimate itself gives the transitions the
    batch made while skipping quiet estimates."""
    for log in _analyzed(log_paths([logdir]), 40.0):
        if log.result is None:
            continue
        trackers = [AlertTracker(rule) for rule in default_rules()]
        expected = [a for point in log.result.trace for a in judge_estimate(trackers, point.estimate)]
        assert expected == log.result.transitions


def test_changes_is_exactly_where_update_changes_a_tracker():
    """AlertTracker.changes, asked before each row, holds where update then changes the
    tracker (its state or the start of its condition) and nowhere else: values around each
    threshold and its hysteresis, NaN, excitation lost and back, times past for_s and clear_s."""
    rng = np.random.default_rng(11)
    for rule in default_rules():
        tracker = AlertTracker(rule)
        t = np.cumsum(rng.choice([0.2, 0.2, 1.0, 4.0], 3000))
        levels = rule.threshold + np.array([-0.2, -0.06, -0.05, -0.04, 0.0, 0.01, 0.3])
        value = rng.choice(levels, len(t))
        value = np.where(rng.random(len(t)) < 0.02, np.nan, value)
        value = np.where(rng.random(len(t)) < 0.5, np.repeat(value[::10], 10)[: len(t)], value)  # runs of a level
        excited = rng.random(len(t)) < 0.9
        seen = set()
        for k in range(len(t)):
            want = tracker.changes(t[k : k + 1], value[k : k + 1], excited[k : k + 1])[0]
            before = (tracker.state, tracker._since)
            tracker.update(t[k], value[k], excited[k])
            assert bool(want) == ((tracker.state, tracker._since) != before), (rule, k, before)
            seen.add((before[0], before[1] is None, bool(want)))
        assert len(seen) >= 7, seen  # every state, changing and not


def test_log_columns_are_the_records_fields_none_as_nan():
    """Records to columns (LogColumns.from_fixes): the usual floats, a command missing (None)
    and a measured shaft speed on one record only, and records that lack the optional fields."""
    fix = LogFix(t_s=1.0, lat_deg=63.0, lon_deg=10.0, sog_mps=1.5, cog_deg=90.0, port_rpm_cmd=800.0, stbd_rpm_cmd=700.0)
    fixes = [
        fix,
        msgspec.structs.replace(fix, t_s=2.0, port_rpm_cmd=None, stbd_rpm_cmd=None),
        msgspec.structs.replace(fix, t_s=3.0, port_rpm_meas=790.0),
    ]
    cols = LogColumns.from_fixes(fixes, commands=True)
    assert cols.t_s.tolist() == [1.0, 2.0, 3.0] and cols.cog_deg.tolist() == [90.0] * 3
    np.testing.assert_array_equal(cols.rpm, [[800.0, 700.0], [np.nan, np.nan], [800.0, 700.0]])
    np.testing.assert_array_equal(cols.rpm_meas, [[np.nan, np.nan], [np.nan, np.nan], [790.0, np.nan]])
    assert LogColumns.from_fixes(fixes[:2], commands=True).rpm_meas is None  # nothing measured

    bare = [SimpleNamespace(t_s=1.0, lat_deg=63.0, lon_deg=10.0, sog_mps=1.5, cog_deg=90.0)]
    cols = LogColumns.from_fixes(bare, commands=True)
    assert np.isnan(cols.rpm).all() and cols.rpm_meas is None and cols.lat_deg.tolist() == [63.0]
