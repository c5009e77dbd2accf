"""Fake instruments that speak the real devices' protocols, for tests and for trying a deployment
without hardware: ``ris-testbed fake-device {opensourceris,openris,scpi,grbl,lab}``.

Serial devices live on a pseudo-terminal (``os.openpty``): the fake keeps a stable symlink
(``path``) to the current pty slave, so a driver configured with ``port: <path>`` reconnects to
the new pty after ``drop()``, as it would to a USB adapter that re-enumerates. Network devices
listen on 127.0.0.1 (port 0 picks a free one).

Every fake can misbehave: set ``mode`` to

``"normal"``   answer as the device would;
``"silent"``   swallow everything, answer nothing (a hung device);
``"garbage"``  process commands but answer junk;
``"drop"``     on the next command, drop the link instead of answering (then back to normal).

``drop()`` drops the link at once. ``rx`` holds every byte received (for wire-level tests) and
``connections`` counts links made.

In memory: ``memory_link(where)`` gives a ``ris_core.drivers.links.MemoryLink`` to the fake (no
pty, no socket, no ``start()``); put it in a driver's ``link`` (``in_memory(driver, fake)`` of
ris_testbed.fakes.memory does). The fake then answers in the event loop's time, so on a
virtual-clock loop a timeout costs no wall time.
"""

from ris_testbed.fakes.base import GARBAGE_LINE, MODES, FakeDevice, MemoryEnd, PtyFake, Session, TcpFake
from ris_testbed.fakes.grbl import FakeGrbl
from ris_testbed.fakes.lab import FakeLab
from ris_testbed.fakes.openris import FakeOpenRis
from ris_testbed.fakes.opensourceris import FakeOpenSourceRis
from ris_testbed.fakes.scpi import FakeScpiInstrument

__all__ = [
    "MODES",
    "FakeDevice",
    "MemoryEnd",
    "PtyFake",
    "TcpFake",
    "FakeOpenSourceRis",
    "FakeOpenRis",
    "FakeScpiInstrument",
    "FakeGrbl",
    "FakeLab",
]
