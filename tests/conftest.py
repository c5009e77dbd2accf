import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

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
