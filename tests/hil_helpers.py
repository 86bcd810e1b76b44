"""Shared by the tests that run the hil/ rigs."""

from __future__ import annotations

import random
import socket

import pytest


def free_loopback_host(port: int = 30004) -> str:
    """A loopback address where TCP ``port`` is free (ur-rtde's receive interface cannot change the port);
    skips the test when none is found."""
    rng = random.Random()
    for _ in range(50):
        host = f"127.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}.{rng.randrange(2, 255)}"
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            try:
                probe.bind((host, port))
            except OSError:
                continue
        return host
    pytest.skip(f"no loopback address with port {port} free")
