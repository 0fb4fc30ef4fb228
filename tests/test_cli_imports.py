"""`propwatch` builds its parser, and runs `status`, without importing the twin.

numba costs every command a second of CPU and ~90 MB at import, numpy some 20 MB, rerun-sdk
seconds: only the commands that run the twin, the simulator or the tracer import them, inside the
command. Each check runs in a fresh interpreter, since this one has imported everything long ago.
"""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from services import choices
from services.evaluation.campaign import DURATIONS
from services.sim.receiver import RECEIVERS
from services.sim.scenarios import SCENARIOS
from services.sim.sea import SEA_STATES
from services.twin.models import MODELS

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numba", "llvmlite", "numpy", "rerun")


def imported_after(code: str) -> set[str]:
    """Which of HEAVY a fresh interpreter holds after running ``code``."""
    script = textwrap.dedent(code) + f"\nimport sys\nprint('heavy:', *(m for m in {HEAVY!r} if m in sys.modules))\n"
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    last = done.stdout.splitlines()[-1]
    assert last.startswith("heavy:"), done.stdout
    return set(last.split()[1:])


def parsed(argv: list[str]) -> str:
    return f"""
    import contextlib, io
    from services.cli import build_parser
    with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):  # --help exits
        build_parser().parse_args({argv!r})
    """


@pytest.mark.parametrize(
    "argv",
    [["status", "--help"], ["aggregator", "--help"], ["tracer", "--help"], ["alerts", "--help"], ["--help"]],
    ids=" ".join,
)
def test_the_light_commands_help_imports_nothing_heavy(argv):
    assert imported_after(parsed(argv)) == set()


def test_parsing_any_command_imports_nothing_heavy():
    """Parsing is not running: the heavy commands too import the twin only in their run()."""
    argvs = [
        ["vessel", "--id", "otter-1", "--source", "sim:", "--scenario", "s-turn", "--sea", "rough"],
        ["estimator", "--publish-period", "2"],
        ["aggregator", "--warning", "0.2"],
        ["simulate", "--out", "x.csv", "--receiver", "typical"],
        ["calibrate", "x.csv", "--out", "hull.toml"],
        ["analyze", "x.csv", "--model", "otter"],
        ["program", "--model", "kinematic"],
        ["reproduce", "paper-sim"],
        ["demo", "--vessels", "2"],
        ["evaluate", "--size", "small"],
    ]
    code = "from services.cli import build_parser\nparser = build_parser()\n"
    code += "".join(f"parser.parse_args({argv!r})\n" for argv in argvs)
    assert imported_after(code) == set()


def test_status_runs_without_the_twin(tmp_path):
    """`propwatch status` end to end: a session (a lone peer: nobody answers), the query, the
    error; no twin, no numpy."""
    config = tmp_path / "peer.json5"
    config.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    code = f"""
    from services.cli import main
    assert main(["status", "--zenoh-config", {str(config)!r}, "--timeout", "0.2"]) == 2
    """
    assert imported_after(code) == set()


def test_the_check_sees_the_twin():
    """The checks above can fail: the twin imported is seen."""
    assert {"numba", "numpy"} <= imported_after(parsed(["status", "--help"]) + "import services.twin.twin\n")


@pytest.mark.parametrize(
    "names, real",
    [
        (choices.MODEL_NAMES, MODELS),
        (choices.SCENARIO_NAMES, SCENARIOS),
        (choices.SEA_STATE_NAMES, SEA_STATES),
        (choices.RECEIVER_NAMES, RECEIVERS),
        (choices.CAMPAIGN_SIZES, DURATIONS),
    ],
    ids=("models", "scenarios", "sea states", "receivers", "campaign sizes"),
)
def test_the_cli_choices_are_the_real_names(names, real):
    """services.choices repeats the dicts' keys so the parser need not import them: in step."""
    assert names == tuple(sorted(real))
