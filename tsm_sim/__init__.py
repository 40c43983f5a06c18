"""tsm_sim: DEM simulation of a tumbler screening machine (Alkhaldi & Eberhard 2007).

The ROS-free core: scene validation (scene), kinematics, geometry and machine contacts, contact laws,
neighbour search, integrators, feed and counting, driven by the Simulator.
"""
import hashlib
import os
import shutil
from pathlib import Path

__version__ = "0.1.0"
_KERNEL_MODULES = ("contact", "geometry", "forces", "neighbours", "integrate", "kinematics")


def _numba_cache_dir():
    """Point numba's cache at a folder keyed by the hash of this package's sources.

    numba invalidates a cached kernel only when the file that defines it changes, not when a function
    it inlines from another module does; keying the folder on all kernel sources makes every kernel edit recompile.
    Older folders are removed. A user's NUMBA_CACHE_DIR is respected.
    """
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    here = Path(__file__).resolve().parent
    digest = hashlib.sha1(b"".join((here / f"{m}.py").read_bytes() for m in _KERNEL_MODULES)).hexdigest()[:12]
    root = here / "__pycache__"
    target = root / f"numba-{digest}"
    try:
        target.mkdir(parents=True, exist_ok=True)
        for old in root.glob("numba-*"):
            if old != target:
                shutil.rmtree(old, ignore_errors=True)
    except OSError:
        return  # read-only install: numba falls back to its own locations
    import numba
    numba.config.CACHE_DIR = str(target)


_numba_cache_dir()
