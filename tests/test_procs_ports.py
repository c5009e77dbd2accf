"""Free ports for daemons when test workers (or demos) share a machine: a range of one's own."""

from __future__ import annotations

import socket

import pytest

from ris_testbed import procs


def test_ports_come_from_the_range_in_turn_and_skip_one_in_use(monkeypatch):
    monkeypatch.setenv(procs.PORT_RANGE_ENV, "23000-23010")
    monkeypatch.setattr(procs, "_next_port", 23000)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(("127.0.0.1", 23001))
        first = procs.free_udp_ports(3)
    assert first == [23000, 23002, 23003]  # 23001 is taken: skipped, not handed out
    assert procs.free_udp_ports(2) == [23004, 23005]  # in turn: a released port is not reused at once
    assert all(23000 <= p < 23010 for p in procs.free_udp_ports(8))  # wraps within the range


def test_a_range_too_small_or_malformed_is_one_error(monkeypatch):
    monkeypatch.setenv(procs.PORT_RANGE_ENV, "23000-23002")
    with pytest.raises(OSError, match="fewer than 3 free UDP ports"):
        procs.free_udp_ports(3)
    for bad in ("23000", "a-b", "80-90", "23010-23000"):
        monkeypatch.setenv(procs.PORT_RANGE_ENV, bad)
        with pytest.raises(ValueError, match=procs.PORT_RANGE_ENV):
            procs.free_udp_ports(1)


def test_without_a_range_the_kernel_picks(monkeypatch):
    monkeypatch.delenv(procs.PORT_RANGE_ENV, raising=False)
    ports = procs.free_udp_ports(4)
    assert len(set(ports)) == 4 and all(p > 0 for p in ports)
