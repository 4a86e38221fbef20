"""docker-compose.yml and the Dockerfile (Docker cannot run here): they parse, and every
command they run is a real entry point of the package with options it accepts."""

from __future__ import annotations

import json
import re

import click
import yaml

from service.cli import cli
from tests.svc_helpers import ROOT

COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def check_command(argv: list[str]) -> None:
    assert argv[0] == "meshgen", argv  # the console script of pyproject.toml
    assert 'meshgen = "service.cli:main"' in (ROOT / "pyproject.toml").read_text()
    command = cli.commands[argv[1]]
    ctx = command.make_context(argv[1], list(argv[2:]))  # raises on unknown options
    assert isinstance(ctx, click.Context)


def test_every_service_command_is_an_entry_point():
    ours = {n: s for n, s in COMPOSE["services"].items() if s.get("image") == "meshgen"}
    assert set(ours) == {"api", "worker"}
    for service in ours.values():
        check_command(service["command"])
    cmd = re.search(r"^CMD (.+)$", (ROOT / "Dockerfile").read_text(), re.M).group(1)
    check_command(json.loads(cmd))


def test_redis_durable_and_healthy_workers_scalable():
    s = COMPOSE["services"]
    redis = s["redis"]
    assert "--appendonly" in redis["command"] and "yes" in redis["command"]
    assert redis["healthcheck"]["test"][-1] == "ping"
    for name in ("api", "worker"):
        assert s[name]["restart"] in ("unless-stopped", "always")
        assert "meshgen-data:/data" in s[name]["volumes"]
        assert s[name]["depends_on"]["redis"]["condition"] == "service_healthy"
        assert s[name]["environment"]["MESHGEN_REDIS_URL"].startswith("redis://redis:")
    worker = s["worker"]
    assert "ports" not in worker and "container_name" not in worker  # --scale worker=N
    assert set(COMPOSE["volumes"]) == {"redis-data", "meshgen-data"}
