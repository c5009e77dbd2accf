import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import atexit
import os
import shutil
import tempfile

# The codebook algorithm caches on disk; the suite must never write to the user's ~/.cache.
if "RIS_TESTBED_CACHE" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="ris-testbed-cache-")
    os.environ["RIS_TESTBED_CACHE"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
