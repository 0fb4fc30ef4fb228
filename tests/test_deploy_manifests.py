"""deploy/compose.yaml and deploy/k8s/ parse, name only files that exist (deploy/zenoh/, the
PKI that tools/fleet_pki.py writes), run commands the propwatch CLI accepts, and agree with the
Dockerfile on the image, the config directory and the certificate directory. No Docker engine
or cluster runs here: this is what can be checked without one."""

import importlib.metadata
import json
import re
import shlex
import tomllib
from pathlib import Path

import pytest
import yaml

from services.cli import build_parser
from tests.test_deploy import TLS_DIR, ZENOH, dockerfile_instructions, new_pki

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
CONFIG_DIR = "/etc/propwatch/zenoh"
VERSION = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
IMAGE = f"propwatch:{VERSION}"
ZENOH_MINOR = ".".join(importlib.metadata.version("eclipse-zenoh").split(".")[:2])


@pytest.fixture(scope="module")
def compose():
    return yaml.safe_load((DEPLOY / "compose.yaml").read_text())


@pytest.fixture(scope="module")
def k8s():
    return [doc for path in sorted((DEPLOY / "k8s").glob("*.yaml")) for doc in yaml.safe_load_all(path.read_text())]


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return new_pki(tmp_path_factory.mktemp("manifests"), ["sim-1", "sim-2", "sim-3"])[0]


def propwatch_argv(service: dict) -> list[str]:
    """The propwatch arguments a compose service runs (its command, or its sh -c entrypoint)."""
    if "entrypoint" in service:
        shell, flag, script = service["entrypoint"]
        assert (shell, flag) == ("sh", "-c") and script.startswith("exec propwatch ")
        # as sh would run it: compose turns $$ into $, the command substitution gives a word
        return shlex.split(re.sub(r"\$\$\([^)]*\)", "20260101T000000Z", script))[2:]
    return service["command"]


def check_propwatch_args(argv: list[str]) -> None:
    """The CLI takes them, and every Zenoh config named is one of deploy/zenoh/, by the path
    the image and the mounts give it."""
    args = build_parser().parse_args(argv)
    path = Path(args.zenoh_config)
    assert str(path.parent) == CONFIG_DIR and (ZENOH / path.name).is_file(), argv


def test_the_dockerfile_builds_one_slim_non_root_image_that_runs_propwatch():
    found = dockerfile_instructions()
    assert len(found["FROM"]) == 2 and all("-slim" in base for base in found["FROM"])
    final = (DEPLOY / "Dockerfile").read_text().split("\nFROM ")[-1]
    assert "apt-get" not in final and "pip install" not in final  # nothing is built in the final stage
    assert found["USER"][-1].split(":")[0] not in ("0", "root")
    assert found["ENTRYPOINT"] == ['["propwatch"]']
    copies = [line.split() for line in found["COPY"] if not line.startswith("--from")]
    for *sources, _ in copies:
        assert all((ROOT / source).exists() for source in sources), sources
    assert ["deploy/zenoh", CONFIG_DIR] in copies
    health = found["HEALTHCHECK"][0]
    assert f"{CONFIG_DIR}/shore.json5" in health and '"status"' in health


def final_stage() -> list[tuple[str, str]]:
    """The final stage's instructions in order, (KEYWORD, rest), continuation lines joined."""
    text = re.sub(r"\\\n\s*", " ", (DEPLOY / "Dockerfile").read_text())
    lines = [line for line in text.splitlines() if line.strip() and not line.startswith("#")]
    last_from = max(i for i, line in enumerate(lines) if line.upper().startswith("FROM "))
    return [(line.partition(" ")[0].upper(), line.partition(" ")[2].strip()) for line in lines[last_from:]]


def test_the_image_compiles_the_twin_at_build_into_the_cache_it_runs_with():
    """The twin's compiled loops are compiled when the image is built, as the services' user and
    into the PROPWATCH_CACHE the containers run with: a first start reads them, not ~17 s of
    compiling (services/twin/compiled.py, services.twin.fleet.warm_up)."""
    env: dict[str, str] = {}
    user = None
    warm_up = None  # (env, user) the warm-up RUN sees
    for keyword, rest in final_stage():
        if keyword == "ENV":
            env.update(word.split("=", 1) for word in shlex.split(rest))
        elif keyword == "USER":
            user = rest
        elif keyword == "RUN" and "warm_up()" in rest:
            assert warm_up is None, "one warm-up"
            words = shlex.split(rest)
            inline = dict(w.split("=", 1) for w in words[: next(i for i, w in enumerate(words) if "=" not in w)])
            assert words[len(inline) :] == [
                "python",
                "-c",
                "from services.twin.fleet import warm_up; warm_up()",
            ]
            warm_up = ({**env, **inline}, user)
    assert warm_up is not None, "no RUN of services.twin.fleet.warm_up() in the final stage"
    build_env, build_user = warm_up
    cache = env.get("PROPWATCH_CACHE")
    assert cache and cache.startswith("/"), "the image sets PROPWATCH_CACHE"
    assert build_env.get("PROPWATCH_CACHE") == cache  # compiled where the containers look
    assert build_env["PATH"].startswith("/opt/propwatch/bin:")  # the image's python, with propwatch
    assert build_user == user and user.split(":")[0] == "10001"  # as the services run, so they own it
    # made for the propwatch user before the warm-up (numba caches only where it can write)
    made = [rest for keyword, rest in final_stage() if keyword == "RUN" and "install -d -o propwatch" in rest]
    assert any(cache in shlex.split(rest) for rest in made), f"{cache} made owned by propwatch"
    volumes = [v for keyword, rest in final_stage() if keyword == "VOLUME" for v in json.loads(rest)]
    assert not any(cache == v or cache.startswith(v + "/") for v in volumes)  # a mount would hide it


def test_compose_runs_every_service_from_the_image_with_its_own_identity(compose, pki):
    services = dict(compose["services"])
    router = services.pop("router")
    # the operators' own tools beside propwatch (tests/test_deploy_ops.py checks them)
    observability = {n for n, s in services.items() if s.get("image") != IMAGE}
    assert observability == {"prometheus", "alertmanager", "grafana"}
    services = {n: s for n, s in services.items() if n not in observability}
    assert router["image"].startswith(f"eclipse/zenoh:{ZENOH_MINOR}.")
    assert router["command"] == ["-c", f"{CONFIG_DIR}/router.json5"]
    assert {"7447:7447/tcp", "7447:7447/udp"} <= set(router["ports"])
    everything = {"router": router, **services}
    for name, service in everything.items():
        assert "network_mode" not in service and service["restart"] in ("unless-stopped", "always", "on-failure"), name
        mounts = dict(reversed(v.split(":")[:2]) for v in service["volumes"])
        assert mounts[CONFIG_DIR] == "./zenoh" and (DEPLOY / "zenoh").is_dir()
        identity = mounts[TLS_DIR.rstrip("/")]
        assert identity.startswith("./pki/") and (pki / identity.removeprefix("./pki/") / "cert.pem").is_file(), name
        if name == "router":
            continue
        assert service["image"] == IMAGE and service["build"] == {"context": "..", "dockerfile": "deploy/Dockerfile"}
        assert (DEPLOY / service["build"]["context"] / service["build"]["dockerfile"]).is_file()
        argv = propwatch_argv(service)
        check_propwatch_args(argv)
        role = argv[0]
        if role == "vessel":
            vessel = argv[argv.index("--id") + 1]
            assert identity == f"./pki/vessels/{vessel}" and service["profiles"] == ["sim"]
            assert service["healthcheck"] == {"disable": True}
        else:
            assert identity == f"./pki/shore/{role}" and "profiles" not in service
    assert services["estimator"]["deploy"]["replicas"] == 2
    named = set(compose["volumes"])
    assert "journal:/var/lib/propwatch/journal" in services["aggregator"]["volumes"] and "journal" in named
    assert "--journal" in services["aggregator"]["command"] and "/var/lib/propwatch/journal/" in " ".join(
        services["aggregator"]["command"]
    )
    assert "recordings:/var/lib/propwatch/recordings" in services["tracer"]["volumes"] and "recordings" in named
    tracer = build_parser().parse_args(propwatch_argv(services["tracer"]))
    assert tracer.save.startswith("/var/lib/propwatch/recordings/fleet-") and tracer.save.endswith(".rrd")


def test_the_committed_router_acl_lists_exactly_the_simulated_fleet(compose):
    sim = sorted(
        s["command"][s["command"].index("--id") + 1]
        for s in compose["services"].values()
        if s.get("profiles") == ["sim"]
    )
    acl = sorted(re.findall(r'"cert_common_names": \["([^"]+)"\]', (ZENOH / "router.json5").read_text()))
    assert sim == acl == ["sim-1", "sim-2", "sim-3"]
    # the sim vessels reach the router by the name vessel.json5 connects to
    assert "router.fleet.example" in (ZENOH / "vessel.json5").read_text()
    assert compose["services"]["router"]["networks"]["fleet"]["aliases"] == ["router.fleet.example"]


def test_the_k8s_manifests_use_the_same_image_configs_and_certificate_paths(k8s, compose):
    kinds = {(doc["kind"], doc["metadata"]["name"]) for doc in k8s}
    assert {
        ("Deployment", "router"),
        ("Service", "router"),
        ("Deployment", "estimator"),
        ("StatefulSet", "aggregator"),
    } <= kinds
    workloads = {doc["metadata"]["name"]: doc for doc in k8s if doc["kind"] in ("Deployment", "StatefulSet")}
    assert workloads["estimator"]["spec"]["replicas"] == 2
    for name, doc in workloads.items():
        pod = doc["spec"]["template"]["spec"]
        (container,) = pod["containers"]
        mounts = {m["mountPath"]: m["name"] for m in container["volumeMounts"]}
        volumes = {v["name"]: v for v in pod["volumes"]}
        assert volumes[mounts[CONFIG_DIR]]["configMap"]["name"] == "propwatch-zenoh"
        assert volumes[mounts[TLS_DIR.rstrip("/")]]["secret"]["secretName"] == f"propwatch-tls-{name}"
        if name == "router":
            assert container["image"] == compose["services"]["router"]["image"]
            assert container["args"] == ["-c", f"{CONFIG_DIR}/router.json5"]
            continue
        assert container["image"] == IMAGE and container["args"][0] == name
        check_propwatch_args(container["args"])
        assert pod["securityContext"]["runAsNonRoot"] is True
    aggregator = workloads["aggregator"]
    (claim,) = aggregator["spec"]["volumeClaimTemplates"]
    (container,) = aggregator["spec"]["template"]["spec"]["containers"]
    assert {"name": claim["metadata"]["name"], "mountPath": "/var/lib/propwatch/journal"} in container["volumeMounts"]
    assert "/var/lib/propwatch/journal/alerts.sqlite" in container["args"]
