"""The image: torch's CPU build by default (the wheel index a build argument), pinned as the
project pins it; docker-compose.yml passes the same argument."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
CPU_INDEX = "https://download.pytorch.org/whl/cpu"


def _args(dockerfile: str) -> dict[str, str]:
    return dict(re.findall(r"^ARG (\w+)=(\S+)$", dockerfile, re.M))


def test_the_image_installs_the_pinned_cpu_torch_by_default():
    dockerfile = (ROOT / "Dockerfile").read_text()
    args = _args(dockerfile)
    assert args["TORCH_INDEX_URL"] == CPU_INDEX
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert f"torch=={args['TORCH_VERSION']}" in deps
    install = next(line for line in dockerfile.splitlines() if "torch==" in line)
    assert '--index-url "${TORCH_INDEX_URL}"' in install and "${TORCH_VERSION}" in install
    # torch before the project: `pip install -e .` then finds it and keeps it
    assert dockerfile.index(install) < dockerfile.index("pip install --no-cache-dir -e .")


def test_compose_builds_with_the_cpu_index_unless_told_otherwise():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    for name, service in compose["services"].items():
        if "build" in service:
            assert service["build"]["args"]["TORCH_INDEX_URL"] == \
                "${TORCH_INDEX_URL:-" + CPU_INDEX + "}", name
