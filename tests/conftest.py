"""Shared fixtures: a real server on loopback with a real SQLite file."""

from __future__ import annotations

import secrets

import pytest
import torch

torch.set_num_threads(1)  # 2 threads ran ~22x slower on 2 cores for this workload


@pytest.fixture
def admin_token() -> str:
    return secrets.token_urlsafe(16)


@pytest.fixture
def live_server(tmp_path, admin_token):
    from client.embedded import EmbeddedServer

    with EmbeddedServer(tmp_path / "data", admin_token) as srv:
        yield srv
