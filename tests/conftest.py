"""Test configuration: Warp kernels are cached under the repository (a directory the run controls)."""

import os
import pathlib
import sys

import warp as wp

_ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:  # the benchmarks' tests import them, from wherever pytest starts
    sys.path.insert(0, str(_ROOT))
_CACHE = os.environ.get("WARP_DEM_KERNEL_CACHE", str(_ROOT / ".warp_cache"))
wp.config.kernel_cache_dir = _CACHE
wp.config.quiet = True
wp.init()
