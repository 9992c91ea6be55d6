"""Ports for the Ray nodes the tests start with `ray start`: every port of a node its own."""

import random
import socket


def allocate_ports(count: int) -> list[int]:
    """Free ports from a random block of 20000-32767: below the kernel's ephemeral range (so no
    OS-assigned port takes one later) and clear of Ray's defaults (6379, 8265, 10001-19999,
    52365) that other clusters on this machine use."""
    ports, port = [], random.randrange(20000, 32768 - 2 * count)
    while len(ports) < count:
        assert port < 32768, "no free ports below 32768"
        with socket.socket() as s:
            try:
                s.bind(("", port))  # all addresses: Ray binds some ports on 0.0.0.0
                ports.append(port)
            except OSError:
                pass
        port += 1
    return ports
