"""docker/Dockerfile and docker/compose.yaml: structure, and the start command is `slamd serve`.

No Docker engine runs here, so nothing is built; the files are parsed and cross-checked,
and the image's start command is checked against the real `slamd serve --help`.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
DATA_DIR = "/data"
PORT = "8000"


def dockerfile_instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) in order; continuation lines joined, comments dropped."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if line.startswith("#"):
            continue  # a comment inside a continued instruction
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        full = (pending + line).strip()
        pending = ""
        instr, _, args = full.partition(" ")
        out.append((instr.upper(), args.strip()))
    return out


def exec_form(args: str) -> list[str]:
    value = json.loads(args)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value), args
    return value


@pytest.fixture(scope="module")
def dockerfile() -> list[tuple[str, str]]:
    return dockerfile_instructions(DOCKER / "Dockerfile")


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def last(instructions: list[tuple[str, str]], name: str) -> str:
    found = [args for instr, args in instructions if instr == name]
    assert found, f"Dockerfile has no {name}"
    return found[-1]


def start_command(instructions: list[tuple[str, str]]) -> list[str]:
    return exec_form(last(instructions, "ENTRYPOINT")) + exec_form(last(instructions, "CMD"))


def test_dockerfile_base_user_libraries_port(dockerfile):
    assert last(dockerfile, "FROM").startswith("python:3.11-slim")
    user = last(dockerfile, "USER")
    assert user not in ("root", "0") and not user.startswith("0:")
    runs = " ".join(args for instr, args in dockerfile if instr == "RUN")
    assert "libusb-1.0-0" in runs  # open3d does not import without it
    assert "useradd" in runs
    assert PORT in last(dockerfile, "EXPOSE").split()
    assert DATA_DIR in exec_form(last(dockerfile, "VOLUME"))


def test_dockerfile_healthcheck_probes_healthz_without_curl(dockerfile):
    check = last(dockerfile, "HEALTHCHECK")
    assert "CMD" in check and f"127.0.0.1:{PORT}/healthz" in check
    assert "curl" not in check and "wget" not in check  # neither is in the slim image
    probe = exec_form(check.split("CMD", 1)[1].strip())
    assert probe[0] == "python"


def test_image_starts_slamd_serve_on_the_volume(dockerfile, compose):
    cmd = start_command(dockerfile)
    assert cmd[:2] == ["slamd", "serve"]
    options = dict(zip(cmd[2::2], cmd[3::2], strict=True))
    assert options == {"--host": "0.0.0.0", "--port": PORT, "--data-dir": DATA_DIR}
    service = compose["services"]["slamd"]
    if "command" in service:  # compose's override must say the same
        assert ["slamd", *service["command"]] == cmd


def test_compose_service_structure(compose):
    service = compose["services"]["slamd"]
    build = service["build"]
    assert (DOCKER / build["context"]).resolve() == ROOT
    assert (ROOT / build["dockerfile"]).resolve() == (DOCKER / "Dockerfile").resolve()
    assert f"{PORT}:{PORT}" in [str(p) for p in service["ports"]]
    assert service["restart"] == "unless-stopped"

    mounts = [str(v).split(":") for v in service["volumes"]]
    named = {source: target for source, target, *_ in mounts}
    data_volumes = [source for source, target in named.items() if target == DATA_DIR]
    assert data_volumes, f"no volume mounted at {DATA_DIR}"
    assert data_volumes[0] in compose["volumes"], "the data volume must be a named volume"
    assert not data_volumes[0].startswith((".", "/")), "a bind mount is not a named volume"

    health = service["healthcheck"]
    test = health["test"]
    assert test[0] in ("CMD", "CMD-SHELL")
    assert any(f"127.0.0.1:{PORT}/healthz" in part for part in test)
    for key in ("interval", "timeout", "retries"):
        assert key in health


def test_dockerignore_keeps_what_the_image_copies(dockerfile):
    ignore = (DOCKER / "Dockerfile.dockerignore").read_text().split()
    assert ignore[0] == "*" or "*" in ignore
    kept = {line[1:].rstrip("/") for line in ignore if line.startswith("!")}
    for instr, args in dockerfile:
        if instr == "COPY":
            *sources, _dest = args.split()
            for source in sources:
                assert source.rstrip("/") in kept, f"COPY {source} is excluded from the context"


def test_dashboard_ships_in_the_package():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "static/*" in pyproject["tool"]["setuptools"]["package-data"]["server"]
    assert (ROOT / "server" / "static" / "index.html").is_file()


def _slamd() -> list[str]:
    script = Path(sys.executable).parent / "slamd"
    if script.exists():
        return [str(script)]
    found = shutil.which("slamd")
    assert found, "the slamd console script is not installed (pip install -e .)"
    return [found]


def test_slamd_serve_accepts_the_image_flags(dockerfile):
    cmd = start_command(dockerfile)
    done = subprocess.run(
        [*_slamd(), *cmd[1:2], "--help"], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    for flag in cmd[2::2]:
        assert flag in done.stdout, f"`slamd serve --help` does not list {flag}"


def test_slamd_replay_is_a_command():
    done = subprocess.run(
        [*_slamd(), "replay", "--help"], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    for flag in ("--url", "--map", "--rate", "--fast", "--batch", "--robot"):
        assert flag in done.stdout
