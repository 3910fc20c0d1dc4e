"""Shared fixtures: free loopback ports for real Zenoh sessions."""

from __future__ import annotations

import socket

import pytest


def pick_free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture
def free_port() -> int:
    return pick_free_port()
