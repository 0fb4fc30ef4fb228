"""The services' settings: defaults < TOML file < PROPWATCH_* environment < flags, each typed."""

import os
import re
import socket

import msgspec
import pytest

from services.alerting.rule import CRITICAL_LOSS, WARNING_LOSS
from services.cli import build_parser, main
from services.commands import aggregator_core
from services.settings import AggregatorSettings, EstimatorSettings, load_settings


class Toggles(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The services have no bool or int setting yet: the loader's handling of them, tested here."""

    verbose: bool = False
    quiet: bool = True
    count: int = 1


@pytest.fixture(autouse=True)
def clean_environment(monkeypatch):
    """Whatever PROPWATCH_* the shell running the tests has set stays out of them."""
    for var in [v for v in os.environ if v.startswith("PROPWATCH_")]:
        monkeypatch.delenv(var)


def write(tmp_path, text):
    path = tmp_path / "propwatch.toml"
    path.write_text(text)
    return str(path)


def test_the_defaults_are_the_structs():
    got = load_settings(AggregatorSettings, "aggregator")
    assert got == AggregatorSettings(
        journal="propwatch-alerts.sqlite",
        warning=WARNING_LOSS,
        critical=CRITICAL_LOSS,
        for_s=10.0,
        clear_s=10.0,
        stale_s=10.0,
        link_lost_s=60.0,
        stalled_s=10.0,
        silence=[],
    )
    est = load_settings(EstimatorSettings, "estimator")
    assert (est.hulls, est.publish_period, est.learn, est.max_fix_rate, est.max_command_rate, est.step_period) == (
        None,
        1.0,
        0.0,
        25.0,
        50.0,
        0.005,
    )
    assert est.id == re.sub(r"[^a-z0-9-]", "-", f"{socket.gethostname().lower()}-{os.getpid()}")


def test_flag_beats_env_beats_file_beats_default(tmp_path, monkeypatch):
    path = write(tmp_path, '[estimator]\nid = "from-file"\nhulls = "/file"\npublish_period = 2.0\nlearn = 1.0\n')
    monkeypatch.setenv("PROPWATCH_PUBLISH_PERIOD", "3.0")
    monkeypatch.setenv("PROPWATCH_LEARN", "4")
    got = load_settings(
        EstimatorSettings,
        "estimator",
        path,
        {"id": "from-flag", "learn": 5.0, "publish_period": None, "keys": "fleet/*"},
    )
    assert got == EstimatorSettings(
        id="from-flag", hulls="/file", publish_period=3.0, learn=5.0, max_fix_rate=25.0, max_command_rate=50.0
    )


def test_a_flag_not_given_leaves_env_and_file_alone(tmp_path, monkeypatch):
    path = write(tmp_path, "[aggregator]\nfor_s = 20.0\n")
    monkeypatch.setenv("PROPWATCH_STALE_S", "2.5")
    args = build_parser().parse_args(["aggregator", "--config", path, "--critical", "0.5"])
    got = load_settings(AggregatorSettings, "aggregator", args.config, vars(args))
    assert (got.for_s, got.stale_s, got.critical, got.warning, got.silence) == (20.0, 2.5, 0.5, WARNING_LOSS, [])


def test_the_flags_keep_their_names_and_append(tmp_path):
    args = build_parser().parse_args(
        [
            "aggregator",
            "--journal",
            "j.sqlite",
            "--for",
            "5",
            "--clear",
            "6",
            "--stale",
            "7",
            "--link-lost",
            "8",
            "--stalled",
            "9",
            "--warning",
            "0.1",
            "--silence",
            "otter-1",
            "--silence",
            "otter-2",
        ]
    )
    got = load_settings(AggregatorSettings, "aggregator", None, vars(args))
    assert got == AggregatorSettings(
        journal="j.sqlite",
        warning=0.1,
        critical=CRITICAL_LOSS,
        for_s=5.0,
        clear_s=6.0,
        stale_s=7.0,
        link_lost_s=8.0,
        stalled_s=9.0,
        silence=["otter-1", "otter-2"],
    )
    args = build_parser().parse_args(
        [
            "estimator",
            "--id",
            "w-1",
            "--hulls",
            "h",
            "--publish-period",
            "0",
            "--learn",
            "120",
            "--max-fix-rate",
            "10",
            "--max-command-rate",
            "20",
            "--step-period",
            "0.02",
        ]
    )
    got = load_settings(EstimatorSettings, "estimator", None, vars(args))
    assert got == EstimatorSettings(
        id="w-1",
        hulls="h",
        publish_period=0.0,
        learn=120.0,
        max_fix_rate=10.0,
        max_command_rate=20.0,
        step_period=0.02,
    )


def test_the_help_texts_read_the_defaults_from_the_structs(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["aggregator", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"loss threshold for warnings ({WARNING_LOSS:g})" in text and f"critical alerts ({CRITICAL_LOSS:g})" in text
    assert "before firing (10)" in text and "link_lost is critical (60)" in text


# the environment: every type a variable can carry


def test_env_string(monkeypatch):
    monkeypatch.setenv("PROPWATCH_JOURNAL", "/var/lib/propwatch/alerts.sqlite")
    monkeypatch.setenv("PROPWATCH_ID", "worker-7")
    assert load_settings(AggregatorSettings, "aggregator").journal == "/var/lib/propwatch/alerts.sqlite"
    assert load_settings(EstimatorSettings, "estimator").id == "worker-7"


@pytest.mark.parametrize("text, value", [("2.5", 2.5), ("3", 3.0), (" 4.25 ", 4.25), ("1e3", 1000.0)])
def test_env_float(monkeypatch, text, value):
    monkeypatch.setenv("PROPWATCH_STALE_S", text)
    got = load_settings(AggregatorSettings, "aggregator").stale_s
    assert got == value and type(got) is float


@pytest.mark.parametrize("text, value", [("7", 7), (" 12 ", 12)])
def test_env_int(monkeypatch, text, value):
    monkeypatch.setenv("PROPWATCH_COUNT", text)
    got = load_settings(Toggles, "toggles").count
    assert got == value and type(got) is int


@pytest.mark.parametrize("text", ["true", "TRUE", "True", "1", "yes", "Yes"])
def test_env_bool_true(monkeypatch, text):
    monkeypatch.setenv("PROPWATCH_VERBOSE", text)
    assert load_settings(Toggles, "toggles").verbose is True


@pytest.mark.parametrize("text", ["false", "FALSE", "False", "0", "no", "NO"])
def test_env_bool_false(monkeypatch, text):
    monkeypatch.setenv("PROPWATCH_QUIET", text)
    assert load_settings(Toggles, "toggles").quiet is False


def test_env_bool_maybe_is_refused_naming_the_variable(monkeypatch):
    monkeypatch.setenv("PROPWATCH_VERBOSE", "maybe")
    with pytest.raises(ValueError) as refused:
        load_settings(Toggles, "toggles")
    assert (
        str(refused.value)
        == "setting verbose from environment variable PROPWATCH_VERBOSE='maybe': expected one of true, 1, yes, false,"
        " 0, no (any case)"
    )


@pytest.mark.parametrize(
    "text, value",
    [
        ("otter-1,otter-2", ["otter-1", "otter-2"]),
        ("otter-1", ["otter-1"]),
        (" otter-1 , otter-2 ,", ["otter-1", "otter-2"]),
        ("", []),
    ],
)
def test_env_list_is_comma_separated(monkeypatch, text, value):
    monkeypatch.setenv("PROPWATCH_SILENCE", text)
    assert load_settings(AggregatorSettings, "aggregator").silence == value


@pytest.mark.parametrize("text, value", [("", None), ("  ", None), ("/etc/propwatch/hulls", "/etc/propwatch/hulls")])
def test_env_optional_empty_is_none(monkeypatch, text, value):
    monkeypatch.setenv("PROPWATCH_HULLS", text)
    assert load_settings(EstimatorSettings, "estimator", flags={"id": "w"}).hulls == value


@pytest.mark.parametrize(
    "cls, var, text, message",
    [
        (
            EstimatorSettings,
            "PROPWATCH_PUBLISH_PERIOD",
            "fast",
            "setting publish_period from environment variable PROPWATCH_PUBLISH_PERIOD='fast':"
            " Expected `float`, got `str`",
        ),
        (
            AggregatorSettings,
            "PROPWATCH_STALE_S",
            "-1",
            "setting stale_s from environment variable PROPWATCH_STALE_S='-1': Expected `float` >= 0.0",
        ),
        (
            EstimatorSettings,
            "PROPWATCH_MAX_FIX_RATE",
            "0",
            "setting max_fix_rate from environment variable PROPWATCH_MAX_FIX_RATE='0': Expected `float` > 0.0",
        ),
        (
            Toggles,
            "PROPWATCH_COUNT",
            "7.5",
            "setting count from environment variable PROPWATCH_COUNT='7.5': Expected `int`, got `str`",
        ),
    ],
)
def test_a_bad_env_value_is_refused_naming_the_variable(monkeypatch, cls, var, text, message):
    monkeypatch.setenv(var, text)
    with pytest.raises(ValueError) as refused:
        load_settings(cls, "service")
    assert str(refused.value) == message


@pytest.mark.parametrize("text", ["Otter-1", "otter-1,fleet/*", "otter-1,-x"])
def test_a_silenced_vessel_must_be_a_vessel_id(monkeypatch, text):
    monkeypatch.setenv("PROPWATCH_SILENCE", text)
    with pytest.raises(
        ValueError,
        match=r"^setting silence from environment variable PROPWATCH_SILENCE=.*: Expected `str` matching regex",
    ):
        load_settings(AggregatorSettings, "aggregator")


# the TOML file


def test_file_table_of_the_service_only(tmp_path):
    path = write(
        tmp_path,
        '[estimator]\nid = "w-2"\n\n[aggregator]\nstale_s = 5\nsilence = ["otter-4"]\njournal = "/data/a.sqlite"\n',
    )
    got = load_settings(AggregatorSettings, "aggregator", path)
    assert (got.stale_s, got.silence, got.journal, got.for_s) == (5.0, ["otter-4"], "/data/a.sqlite", 10.0)
    assert type(got.stale_s) is float
    assert load_settings(
        EstimatorSettings, "estimator", write(tmp_path, "[aggregator]\nstale_s = 5\n"), {"id": "w"}
    ) == EstimatorSettings(id="w")


def test_an_unknown_file_key_is_refused_naming_it_and_the_file(tmp_path):
    path = write(tmp_path, "[aggregator]\ntypo = 1\nstale = 3\nstale_s = 3\n")
    with pytest.raises(ValueError) as refused:
        load_settings(AggregatorSettings, "aggregator", path)
    assert str(refused.value) == f"{path}: unknown [aggregator] settings: stale, typo"


@pytest.mark.parametrize(
    "line, message",
    [
        ('for_s = "ten"', "setting for_s from {path} [aggregator]: Expected `float`, got `str`"),
        ('silence = "otter-1"', "setting silence from {path} [aggregator]: Expected `array`, got `str`"),
        ("link_lost_s = -60", "setting link_lost_s from {path} [aggregator]: Expected `float` >= 0.0"),
    ],
)
def test_a_bad_file_value_is_refused_naming_the_file(tmp_path, line, message):
    path = write(tmp_path, f"[aggregator]\n{line}\n")
    with pytest.raises(ValueError) as refused:
        load_settings(AggregatorSettings, "aggregator", path)
    assert str(refused.value) == message.format(path=path)


def test_a_file_that_is_not_toml_is_refused_naming_it(tmp_path):
    path = write(tmp_path, "[aggregator\n")
    with pytest.raises(ValueError, match=f"^{re.escape(path)}: "):
        load_settings(AggregatorSettings, "aggregator", path)


# the command line


def test_a_bad_flag_value_is_refused(capsys):
    assert main(["aggregator", "--stale", "-1", "--journal", os.devnull]) == 2
    assert (
        capsys.readouterr().err
        == "propwatch: error: setting stale_s from a command-line flag: Expected `float` >= 0.0\n"
    )
    assert main(["estimator", "--id", "Worker/1"]) == 2
    assert capsys.readouterr().err.startswith(
        "propwatch: error: setting id from a command-line flag: Expected `str` matching regex"
    )


def test_the_aggregator_is_built_from_its_settings(tmp_path):
    core = aggregator_core(
        AggregatorSettings(
            journal=str(tmp_path / "a.sqlite"),
            warning=0.2,
            critical=0.5,
            for_s=3.0,
            clear_s=4.0,
            stale_s=5.0,
            link_lost_s=30.0,
            stalled_s=7.0,
            silence=["otter-3"],
        )
    )
    try:
        assert (core.stale_s, core.link_lost_s, core.clear_s, core.stalled_s, core.silenced) == (
            5.0,
            30.0,
            4.0,
            7.0,
            {"otter-3"},
        )
        assert sorted({(r.level, r.threshold, r.for_s, r.clear_s) for r in core.rules}) == [
            ("critical", 0.5, 3.0, 4.0),
            ("warning", 0.2, 3.0, 4.0),
        ]
    finally:
        core.journal.close()
