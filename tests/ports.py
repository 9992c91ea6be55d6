"""Ports for the Ray nodes the tests start with `ray start`: every port of a node its own."""

import random
import socket

#: the block's start from the OS's entropy, not the global ``random``: TrainRunner seeds that
#: (``random.seed(seed)``), so after any in-process training two xdist workers drew the same
#: block, and a port one module had probed free was bound by the other's node before its own
#: (seen: the jobs head's agent lost its HTTP port to the multinode cluster, and every
#: `ray job submit` answered "No available agent")
_BLOCKS = random.SystemRandom()


def allocate_ports(count: int) -> list[int]:
    """Free ports from a random block of 20000-32767: below the kernel's ephemeral range (so no
    OS-assigned port takes one later) and clear of Ray's defaults (6379, 8265, 10001-19999,
    52365) that other clusters on this machine use."""
    ports, port = [], _BLOCKS.randrange(20000, 32768 - 2 * count)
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
