"""tsm_sim: DEM simulation of a tumbler screening machine (Alkhaldi & Eberhard 2007).

The ROS-free core: scene validation (scene), kinematics, the vessel geometry (geometry), the contact laws
(contact), the pair and machine contacts (forces), neighbour search (neighbours), the integrators
(integrate), feed and counting, driven by the Simulator. The ROS 2 node (node) and the ros2-like tool
(rostool) are the only modules here that import rclpy.
"""

import hashlib
import os
import shutil
from pathlib import Path

__version__ = "0.1.0"
_KERNEL_MODULES = (
    "lowlevel",
    "bundles",
    "contact",
    "geometry",
    "forces",
    "neighbours",
    "integrate",
    "kinematics",
    "team",
)


def _numba_cache_dir():
    """Point numba's cache at a folder keyed by the hash of this package's sources.

    numba invalidates a cached kernel only when the file that defines it changes, not when a function
    it inlines from another module does; keying the folder on all kernel sources makes every kernel edit recompile.
    Older folders are removed. A user's NUMBA_CACHE_DIR is respected.
    """
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    here = Path(__file__).resolve().parent
    sources = b"".join((here / f"{m}.py").read_bytes() for m in _KERNEL_MODULES)
    # the portable team fallback (tsm_sim.lowlevel) compiles other code from the same sources: its own folder
    folders = {mode: f"numba-{hashlib.sha1(sources + mode).hexdigest()[:12]}" for mode in (b"", b"portable")}
    root = here / "__pycache__"
    target = root / folders[b"portable" if os.environ.get("TSM_TEAM_PORTABLE", "") == "1" else b""]
    try:
        target.mkdir(parents=True, exist_ok=True)
        for old in root.glob("numba-*"):
            if old.name not in folders.values():
                shutil.rmtree(old, ignore_errors=True)
    except OSError:
        return  # read-only install: numba falls back to its own locations
    import numba

    numba.config.CACHE_DIR = str(target)


_numba_cache_dir()
