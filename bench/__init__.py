"""Benchmarks: they print their figures and write JSON (bench/results/); tests never time anything."""

import subprocess


def commit_of(directory):
    """The git commit a checkout is at (short form), or None when it is not a git checkout."""
    try:
        r = subprocess.run(
            ["git", "-C", str(directory), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=30
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() or None
