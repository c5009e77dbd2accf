import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import asyncio
import atexit
import os
import shutil
import tempfile

# The default key file is ~/.config/ris-testbed/testbed.key: the suite must never read or write the
# user's key, so home is a fresh directory (a test that needs a key makes one, mode 0600).
_home = tempfile.mkdtemp(prefix="ris-testbed-home-")
os.environ["HOME"] = _home
atexit.register(shutil.rmtree, _home, ignore_errors=True)

# The codebook algorithm caches on disk; the suite must never write to the user's ~/.cache.
if "RIS_TESTBED_CACHE" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="ris-testbed-cache-")
    os.environ["RIS_TESTBED_CACHE"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)


# Driver tests in memory run on a virtual clock (ris_testbed.fakes.memory.VirtualClockLoop), so the
# drivers' timeouts and sleeps cost no wall time: mark them (or a module, with pytestmark)
# `virtual_clock`; a test marked `real_io` (a real socket or pty) runs on the ordinary loop.
def pytest_configure(config):
    config.addinivalue_line("markers", "virtual_clock: run on a loop whose clock jumps to the next timer")
    config.addinivalue_line("markers", "real_io: real sockets or ptys: the ordinary event loop, even in a "
                                       "virtual_clock module")


def pytest_asyncio_loop_factories(config, item):
    if item.get_closest_marker("virtual_clock") is not None and item.get_closest_marker("real_io") is None:
        from ris_testbed.fakes.memory import VirtualClockLoop

        return {"virtual_clock": VirtualClockLoop}
    return {"asyncio": asyncio.new_event_loop}
