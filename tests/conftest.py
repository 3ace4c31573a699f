"""Test configuration: Warp kernels are cached under the repository (a directory the run controls)."""

import os
import pathlib

import warp as wp

_CACHE = os.environ.get("WARP_DEM_KERNEL_CACHE", str(pathlib.Path(__file__).resolve().parents[1] / ".warp_cache"))
wp.config.kernel_cache_dir = _CACHE
wp.config.quiet = True
wp.init()
