"""tsm_sim: DEM simulation of a tumbler screening machine (Alkhaldi & Eberhard 2007).

The ROS-free core: scene validation (scene), kinematics, the vessel geometry (geometry), the contact laws
(contact), the pair and machine contacts (forces), neighbour search (neighbours), the integrators
(integrate), feed and counting, driven by the Simulator. The ROS 2 node (node) and the ros2-like tool
(rostool) are the only modules here that import rclpy.
"""

import hashlib
import os
import shutil
import sys
from pathlib import Path

# numba's LLVM optimisation level for the kernels: level 1 compiles them in 11 % less time than numba's
# default 3 and ran the paper scene 6-9 % faster, to the same bits (docs/performance.md). A user's
# NUMBA_OPT wins; so does a numba imported before this package (its configuration is left alone).
if "numba" not in sys.modules:
    os.environ.setdefault("NUMBA_OPT", "1")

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
    # code compiled at each optimisation level (NUMBA_OPT) in a folder of its own, kept beside the others
    level = f"-o{os.environ.get('NUMBA_OPT', '')}"
    target = root / (folders[b"portable" if os.environ.get("TSM_TEAM_PORTABLE", "") == "1" else b""] + level)
    try:
        target.mkdir(parents=True, exist_ok=True)
        for old in root.glob("numba-*"):
            if old.name.split("-o")[0] not in folders.values():
                shutil.rmtree(old, ignore_errors=True)
    except OSError:
        return  # read-only install: numba falls back to its own locations
    import numba

    numba.config.CACHE_DIR = str(target)


_numba_cache_dir()
