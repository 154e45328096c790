"""docker/compose.yml (+ compose.ray.yml) and docker/Dockerfile, checked without a container runtime (none runs here; the image itself is
built by scripts/build_images.sh, not by the test suite).

The compose file must load as YAML with the keys compose needs, build from files that exist, and every service's
command must be accepted by dynamem's own argument parser (a renamed or removed flag fails here, not at
``docker compose up``); the Ray services' ``ray start`` commands must join the head the driver names.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml", reason="needs PyYAML (the dev extra)")

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker" / "compose.yml"
COMPOSE_RAY = ROOT / "docker" / "compose.ray.yml"  # merged over compose.yml: `-f compose.yml -f compose.ray.yml`
DOCKERFILE = ROOT / "docker" / "Dockerfile"


def _compose() -> dict:
    base, ray = yaml.safe_load(COMPOSE.read_text()), yaml.safe_load(COMPOSE_RAY.read_text())
    assert not base["services"].keys() & ray["services"].keys()  # the override adds services, changes none
    return {**base, "services": {**base["services"], **ray["services"]}}


def test_compose_loads_with_the_required_keys():
    c = _compose()
    services = c["services"]
    assert {"router", "server", "shard0", "shard1", "rayhead", "rayworker", "raydriver"} <= services.keys()
    stages = set(re.findall(r"^FROM \S+ AS (\S+)$", DOCKERFILE.read_text(), re.MULTILINE))
    for name, svc in services.items():
        assert {"build", "command"} <= svc.keys(), name
        build = svc["build"]
        assert (COMPOSE.parent / build["context"] / build["dockerfile"]).resolve() == DOCKERFILE, name
        assert build["target"] in stages, (name, build["target"], stages)
        assert isinstance(svc["command"], list) and all(isinstance(w, str) for w in svc["command"]), name
        for dep in svc.get("depends_on", []):
            assert dep in services, (name, dep)
        for vol in svc.get("volumes", []):
            host, _, inside = vol.partition(":")
            assert host.startswith("..") and inside.startswith("/"), vol
    # the Ray services build the image with the ray extra
    assert "ray" in services["raydriver"]["build"]["args"]["EXTRAS"].split(",")


def test_every_dynamem_command_parses():
    from dynamem.cli import build_parser

    parser = build_parser()
    seen = set()
    for name, svc in _compose()["services"].items():
        if svc.get("entrypoint", ["dynamem"]) != ["dynamem"]:
            continue
        args = parser.parse_args(svc["command"])  # SystemExit(2) on an unknown flag or verb
        assert callable(args.func), name
        seen.add(svc["command"][0])
    assert seen == {"router", "serve", "eval"}


def test_shards_cover_the_plan_and_ray_services_meet():
    from dynamem.cli import build_parser

    s = _compose()["services"]
    parser = build_parser()
    shards = sorted(parser.parse_args(s[f"shard{i}"]["command"]).shard for i in (0, 1))
    assert shards == ["0/2", "1/2"]
    driver = parser.parse_args(s["raydriver"]["command"])
    head = s["rayhead"]["command"]
    assert head[:2] == ["start", "--head"] and "--block" in head
    port = head[head.index("--port") + 1]
    assert driver.ray == f"rayhead:{port}"
    worker = s["rayworker"]["command"]
    assert worker[worker.index("--address") + 1] == driver.ray
    router = parser.parse_args(s["router"]["command"]).listen
    assert driver.ray_connect == router == driver.connect  # the workers reach the server through the router


def test_dockerfile_has_the_base_argument_and_the_smoke_steps():
    text = DOCKERFILE.read_text()
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11-slim$", text, re.MULTILINE)
    assert re.search(r"^FROM \$\{BASE_IMAGE\} AS runtime$", text, re.MULTILINE)
    smoke = text.split("AS smoke", 1)[1]
    assert "dynamem --help" in smoke and "import dynamem.client" in smoke and "smoke.py" in smoke
    assert (ROOT / "docker" / "smoke.py").exists()
    # every COPY source exists (a package folder added to pyproject but not to the image fails here)
    for src in re.findall(r"^COPY (\S+)", text, re.MULTILINE):
        assert (ROOT / src).exists(), src
    packages = set(re.findall(r'"dynamem\.[\w.]+" = "([\w/]+)"', (ROOT / "pyproject.toml").read_text()))
    copied = set(re.findall(r"^COPY (\S+) /tmp/src/", text, re.MULTILINE))
    assert {p.split("/")[0] for p in packages} <= copied
