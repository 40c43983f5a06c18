"""Complete message definitions in the ``ros2msg`` encoding that rosbag2 and MCAP writers use.

The text of the type's .msg file comes first; then, for every nested type (depth first, in order of
appearance, each once), a line of 80 '=' characters, a line ``MSG: pkg/Type`` and that type's .msg text.
The .msg files are read from the installed ``share/<pkg>/msg/`` directories; no rclpy import.
"""

from __future__ import annotations

import importlib.util
import os
import re
import sys
from functools import lru_cache
from pathlib import Path

SEPARATOR = "=" * 80
PRIMITIVES = frozenset(
    {
        "bool",
        "byte",
        "char",
        "float32",
        "float64",
        "int8",
        "uint8",
        "int16",
        "uint16",
        "int32",
        "uint32",
        "int64",
        "uint64",
        "string",
        "wstring",
    }
)
_ARRAY = re.compile(r"\[[^\]]*\]$")  # [], [9], [<=5]
_BOUND = re.compile(r"<=\d+$")  # string<=10


def _share_dirs(pkg):
    """Candidate share/<pkg> directories: AMENT_PREFIX_PATH, this interpreter's prefix, the module's."""
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes += [sys.prefix, sys.base_prefix]
    spec = importlib.util.find_spec(pkg)
    if spec is not None and spec.origin:
        # <prefix>/lib/pythonX.Y/site-packages/<pkg>/__init__.py -> <prefix>
        prefixes.append(str(Path(spec.origin).resolve().parents[4]))
    seen = []
    for p in prefixes:
        d = Path(p) / "share" / pkg
        if d not in seen:
            seen.append(d)
    return seen


@lru_cache(maxsize=None)
def msg_path(type_name: str) -> Path:
    """Path of the installed .msg file of 'pkg/Type' or 'pkg/msg/Type'."""
    pkg, name = split_type(type_name)
    for d in _share_dirs(pkg):
        f = d / "msg" / f"{name}.msg"
        if f.is_file():
            return f
    raise FileNotFoundError(f"no {name}.msg for package {pkg!r} (searched {[str(d) for d in _share_dirs(pkg)]})")


def split_type(type_name: str):
    """'pkg/msg/Type' or 'pkg/Type' -> ('pkg', 'Type')."""
    parts = type_name.strip().split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise ValueError(f"not a message type name: {type_name!r}")


def msg_text(type_name: str) -> str:
    """The .msg text of a type, as installed."""
    return msg_path(type_name).read_text(encoding="utf-8")


def field_base_type(token: str, package: str):
    """The complex type 'pkg/Type' a field type token refers to, or None for a primitive.

    Handles arrays (``float64[9]``, ``Point[]``, ``int8[<=5]``), bounded strings (``string<=10``),
    'pkg/Type' and 'pkg/msg/Type', bare 'Header' (std_msgs/Header) and bare names (same package).
    """
    base = _ARRAY.sub("", token)
    base = _BOUND.sub("", base)
    if base in PRIMITIVES:
        return None
    if "/" in base:
        pkg, name = split_type(base)
        return f"{pkg}/{name}"
    if base == "Header":
        return "std_msgs/Header"
    return f"{package}/{base}"


def dependencies(type_name: str):
    """Direct complex field types of a message, in order of appearance, each once ('pkg/Type')."""
    pkg, _ = split_type(type_name)
    out = []
    for line in msg_text(type_name).splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 2:
            continue
        # the type is the first token of fields and constants alike (constants are primitive)
        dep = field_base_type(tokens[0], pkg)
        if dep is not None and dep not in out:
            out.append(dep)
    return out


@lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The complete ros2msg definition of a type ('sensor_msgs/msg/PointCloud2' or 'sensor_msgs/PointCloud2').

    Returns:
        the type's .msg text, then per nested type (depth first, no repeats) the 80 '=' separator line,
        'MSG: pkg/Type' and its .msg text, joined by newlines.
    """
    pkg, name = split_type(type_name)
    root = f"{pkg}/{name}"
    parts = [msg_text(root).rstrip("\n")]
    seen = {root}

    def visit(t):
        for dep in dependencies(t):
            if dep in seen:
                continue
            seen.add(dep)
            parts.append(f"{SEPARATOR}\nMSG: {dep}\n{msg_text(dep).rstrip(chr(10))}")
            visit(dep)

    visit(root)
    return "\n".join(parts) + "\n"


def schema_name(type_name: str) -> str:
    """MCAP schema name of a type: 'pkg/msg/Type' (what rosbag2 writes)."""
    pkg, name = split_type(type_name)
    return f"{pkg}/msg/{name}"
