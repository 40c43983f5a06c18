"""``tsm-sim param|topic|node|service``: the ``ros2`` command-line verbs an operator needs, for machines
that have ROS 2 from the Python package index (where the ``ros2`` tool is not available).

They work on any node and topic of the graph (not only the twin's), call the same services as
``ros2 param``, ``ros2 topic``, ``ros2 node`` and ``ros2 service``, and print what those print, so a
script written against one works with the other:

    tsm-sim param set /tsm_sim machine.speed_rpm 80.0
    tsm-sim param describe /tsm_sim machine.speed_rpm
    tsm-sim topic list -t
    tsm-sim topic info /tsm/particles
    tsm-sim topic hz /clock
    tsm-sim topic echo /diagnostics --once
    tsm-sim node list
    tsm-sim service call /tsm_sim/pause std_srvs/srv/SetBool '{data: true}'
    tsm-sim service call /tsm_sim/pause true          (the short form: the type from the graph)

A parameter value is parsed as YAML, as ``ros2 param set`` does: ``80`` is an integer, ``80.0`` a double;
a service request too (``'{data: true}'``). Without a ros2 daemon the graph is what this process
discovers while it waits (``--spin-time``). Exit codes (tsm_sim.cli_common): 0 done, 1 the work could not
be done (no reply, no message, a refused change), 2 a bad name, type or value (one line).
"""

from __future__ import annotations

import math
import os
import re
import sys
import time

from .cli_common import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, clip, count, positive

WAIT_S = 5.0  # how long to wait for the node, the topic, the service or the next message [s]
SPIN_TIME_S = 4.0  # how long the list verbs gather the graph [s]: DDS discovery re-announces every 3 s
HZ_WINDOW = 10000  # ros2 topic hz's default window [messages]
HZ_PERIOD_S = 1.0  # topic hz prints this often [s]

_TYPE_NAMES = {
    0: "not set",
    1: "boolean",
    2: "integer",
    3: "double",
    4: "string",
    5: "byte array",
    6: "boolean array",
    7: "integer array",
    8: "double array",
    9: "string array",
}
_GET_LABELS = {
    1: ("Boolean value is:", "bool_value"),
    2: ("Integer value is:", "integer_value"),
    3: ("Double value is:", "double_value"),
    4: ("String value is:", "string_value"),
    5: ("Byte values are:", "byte_array_value"),
    6: ("Boolean values are:", "bool_array_value"),
    7: ("Integer values are:", "integer_array_value"),
    8: ("Double values are:", "double_array_value"),
    9: ("String values are:", "string_array_value"),
}
TRUNCATE = 128  # sequences longer than this are cut in echo output, as ros2 topic echo does
_TYPE_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*/((msg|srv)/)?[A-Za-z][A-Za-z0-9_]*$")


class BadInput(ValueError):
    """A bad name, type or value: one line, exit 2."""


def _spin_time(text):
    return positive(text)


def add_parsers(sub, parser_class):
    """Add the param, topic and service sub-commands to tsm-sim's argparse sub-parsers."""
    p = sub.add_parser("param", help="get, set, describe or list a node's parameters (like ros2 param)")
    pv = p.add_subparsers(dest="verb", required=True, parser_class=parser_class)
    s = pv.add_parser("set", help="set a parameter; VALUE is YAML (80 is an integer, 80.0 a double)")
    s.add_argument("node")
    s.add_argument("name")
    s.add_argument("value")
    for verb in ("get", "describe"):
        g = pv.add_parser(verb, help=f"{verb} parameters")
        g.add_argument("node")
        g.add_argument("names", nargs="+")
    lp = pv.add_parser("list", help="list parameter names")
    lp.add_argument("node")

    t = sub.add_parser("topic", help="list, inspect, measure or echo any topic (like ros2 topic)")
    tv = t.add_subparsers(dest="verb", required=True, parser_class=parser_class)
    tl = tv.add_parser("list", help="the topics on the graph, one per line")
    tl.add_argument("-t", "--show-types", action="store_true", help="show each topic's type")
    tl.add_argument("-c", "--count-topics", action="store_true", help="only the number of topics")
    tl.add_argument("--include-hidden-topics", action="store_true", help="also the hidden topics")
    ti = tv.add_parser("info", help="a topic's type and its publisher and subscription counts")
    ti.add_argument("topic")
    ti.add_argument("-v", "--verbose", action="store_true", help="each endpoint: node, QoS profile")
    ti.add_argument(
        "--spin-time",
        type=_spin_time,
        default=SPIN_TIME_S,
        metavar="S",
        help=f"how long to gather the graph [s] (default {SPIN_TIME_S:g})",
    )
    th = tv.add_parser("hz", help="the rate at which a topic is published")
    th.add_argument("topic")
    th.add_argument(
        "-w",
        "--window",
        type=count,
        default=HZ_WINDOW,
        metavar="N",
        help=f"the window of the average [messages] (default {HZ_WINDOW})",
    )
    th.add_argument("--times", type=count, metavar="N", help="print N reports and exit (default: until Ctrl-C)")
    e = tv.add_parser("echo", help="print a topic's messages as YAML, separated by ---")
    e.add_argument("topic")
    e.add_argument("message_type", nargs="?", help="pkg/msg/Type (default: the type on the graph)")
    e.add_argument("--once", action="store_true", help="print one message and exit")
    e.add_argument("--times", type=count, metavar="N", help="print N messages and exit")
    e.add_argument("--no-arr", action="store_true", help="do not print array fields")
    e.add_argument(
        "--timeout",
        type=positive,
        default=WAIT_S,
        metavar="S",
        help=f"with --once or --times: give up after S s without a message (default {WAIT_S:g})",
    )
    for q in (th, e):
        q.add_argument(
            "--spin-time",
            type=_spin_time,
            default=WAIT_S,
            metavar="S",
            help=f"how long to wait for the topic to appear on the graph [s] (default {WAIT_S:g})",
        )
    tl.add_argument(
        "--spin-time",
        type=_spin_time,
        default=SPIN_TIME_S,
        metavar="S",
        help=f"how long to gather the graph [s] (default {SPIN_TIME_S:g})",
    )

    sv = sub.add_parser("service", help="list or call services (like ros2 service)")
    svv = sv.add_subparsers(dest="verb", required=True, parser_class=parser_class)
    sl = svv.add_parser("list", help="the services on the graph, one per line")
    sl.add_argument("-t", "--show-types", action="store_true", help="show each service's type")
    sl.add_argument(
        "--spin-time",
        type=_spin_time,
        default=SPIN_TIME_S,
        metavar="S",
        help=f"how long to gather the graph [s] (default {SPIN_TIME_S:g})",
    )
    c = svv.add_parser(
        "call", help="call a service: NAME TYPE [YAML] as ros2 does, or NAME [true|false] (the type from the graph)"
    )
    c.add_argument("service")
    c.add_argument(
        "args",
        nargs="*",
        metavar="TYPE [VALUES] | DATA",
        help="pkg/srv/Type and the request as YAML ('{data: true}'), or true/false for a SetBool",
    )


def add_node_parser(sub, parser_class):
    """The node sub-command (node list) on its own parser: tsm-sim's ``node`` runs the sim node."""
    n = sub.add_parser("node", help="the nodes on the graph (like ros2 node)")
    nv = n.add_subparsers(dest="verb", required=True, parser_class=parser_class)
    nl = nv.add_parser("list", help="the nodes on the graph, one fully qualified name per line")
    nl.add_argument("-a", "--all", action="store_true", help="also the hidden nodes")
    nl.add_argument("-c", "--count-nodes", action="store_true", help="only the number of nodes")
    nl.add_argument(
        "--spin-time",
        type=_spin_time,
        default=SPIN_TIME_S,
        metavar="S",
        help=f"how long to gather the graph [s] (default {SPIN_TIME_S:g})",
    )


NODE_VERBS = ("list",)


def is_node_verb(argv):
    """``tsm-sim node list ...``: the ros2-like verb, not the sim node run with a scene file."""
    return len(argv) >= 2 and argv[0] == "node" and argv[1] in NODE_VERBS


def main(argv):
    """``tsm-sim node list ...`` (argv from 'node' on); returns the exit code."""
    from .cli_common import Parser

    p = Parser(prog="tsm-sim", description="The ros2-like node verbs.")
    add_node_parser(p.add_subparsers(dest="command", required=True, parser_class=Parser), Parser)
    return run(p.parse_args(argv))


# ---------------------------------------------------------------------------- formatting
def _scalar(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (bytes, bytearray)):  # a byte field (DiagnosticStatus.level): "\0", as ros2 prints it
        v = bytes(v).decode("latin-1")
    if isinstance(v, str):  # quoted where YAML needs it ('a: b', '', 'true', '-1', ...), as ros2 prints
        import yaml

        out = yaml.safe_dump(v, width=float("inf"), allow_unicode=True).rstrip("\n")
        return out[:-3].rstrip("\n") if out.endswith("\n...") else out
    return repr(v) if isinstance(v, float) else str(v)


def _abbreviated(msg, name, n):
    """ros2 topic echo --no-arr's text for a sequence or an array field."""
    ftype = msg.get_fields_and_field_types()[name]
    if ftype.startswith("sequence<"):
        inner = ftype[len("sequence<") :].split(",")[0].rstrip(">")
        if inner.count("/") == 1:
            inner = inner.replace("/", "/msg/")
        return f"'<sequence type: {inner}, length: {n}>'"
    return f"'<array type: {ftype.split('[')[0]}[{n}]>'"


def message_yaml(msg, indent=0, no_arr=False):
    """A message as the YAML block ros2 topic echo prints (sequences longer than TRUNCATE cut)."""
    pad = "  " * indent
    lines = []
    for name in msg.get_fields_and_field_types():
        v = getattr(msg, name)
        if hasattr(v, "get_fields_and_field_types"):
            lines.append(f"{pad}{name}:")
            lines.append(message_yaml(v, indent + 1, no_arr))
        elif isinstance(v, (list, tuple)) or hasattr(v, "tolist") or type(v).__name__ == "array":
            if no_arr:
                lines.append(f"{pad}{name}: {_abbreviated(msg, name, len(v))}")
                continue
            seq = list(v)
            if not seq:
                lines.append(f"{pad}{name}: []")
                continue
            lines.append(f"{pad}{name}:")
            for item in seq[:TRUNCATE]:
                if hasattr(item, "get_fields_and_field_types"):
                    sub = message_yaml(item, indent + 1, no_arr).split("\n")
                    lines.append(f"{pad}- " + sub[0].lstrip())
                    lines.extend(f"{pad}  {s[len(pad) + 2 :]}" if s.startswith(pad + "  ") else s for s in sub[1:])
                else:
                    lines.append(f"{pad}- {_scalar(item)}")
            if len(seq) > TRUNCATE:
                lines.append(f"{pad}- '...'")
        else:
            lines.append(f"{pad}{name}: {_scalar(v)}")
    return "\n".join(lines)


def descriptor_text(d):
    """A ParameterDescriptor as ros2 param describe prints it."""
    out = [f"Parameter name: {d.name}", f"  Type: {_TYPE_NAMES.get(d.type, d.type)}"]
    if d.description:
        out.append(f"  Description: {d.description}")
    out.append("  Constraints:")
    if d.read_only:
        out.append("    Read only: true")
    ranges = list(d.floating_point_range) + list(d.integer_range)
    if ranges:
        out += [f"    Min value: {ranges[0].from_value}", f"    Max value: {ranges[0].to_value}"]
        if ranges[0].step:
            out.append(f"    Step: {ranges[0].step}")
    if d.additional_constraints:
        out.append(f"    Additional constraints: {d.additional_constraints}")
    return "\n".join(out)


# ---------------------------------------------------------------------------- names and types
def _topic_name(node, name, is_service=False):
    """A topic or service name, expanded as ros2 does (relative names under /) and validated."""
    from rclpy.exceptions import InvalidTopicNameException
    from rclpy.expand_topic_name import expand_topic_name
    from rclpy.validate_full_topic_name import validate_full_topic_name

    what = "service" if is_service else "topic"
    try:
        full = expand_topic_name(name, node.get_name(), node.get_namespace())
        validate_full_topic_name(full, is_service=is_service)
    except (ValueError, InvalidTopicNameException) as exc:  # several lines: the first says why
        reason = str(exc).split("\n")[0].split(", at /")[0]
        raise BadInput(f"{clip(name, 80)!r} is not a valid {what} name: {reason}") from None
    return full


def import_type(type_name, kind="msg"):
    """The class of 'pkg/msg/Type' (kind 'msg') or 'pkg/srv/Type' (kind 'srv'); 'pkg/Type' works too.

    Uses rosidl_runtime_py when it is installed, importlib otherwise.

    Raises:
        BadInput: not a type name, or no such type.
    """
    if not _TYPE_RE.match(type_name or ""):
        raise BadInput(
            f"{clip(type_name, 80)!r} is not a {kind} type: pkg/{kind}/Type is required "
            f"(e.g. {'std_msgs/msg/String' if kind == 'msg' else 'std_srvs/srv/SetBool'})"
        )
    parts = type_name.split("/")
    if len(parts) == 3 and parts[1] != kind:
        raise BadInput(f"{type_name!r} is a {parts[1]} type; a {kind} type pkg/{kind}/Type is required")
    pkg, name = parts[0], parts[-1]
    full = f"{pkg}/{kind}/{name}"
    try:
        try:
            from rosidl_runtime_py import utilities

            return (utilities.get_message if kind == "msg" else utilities.get_service)(full)
        except ImportError:
            import importlib

            return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError, ValueError):
        raise BadInput(f"unknown {kind} type {type_name!r}: no {pkg}.{kind}.{name} is installed") from None


def _hidden(name):
    return any(part.startswith("_") for part in name.split("/") if part)


def _spin_for(node, seconds):
    import rclpy

    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        rclpy.spin_once(node, timeout_sec=min(0.05, max(t_end - time.monotonic(), 0.0)))


def _wait_on_graph(node, name, seconds, services=False):
    """The types of topic (or service) ``name`` once the graph has it; [] after ``seconds``."""
    import rclpy

    t_end = time.monotonic() + seconds
    while True:
        listing = node.get_service_names_and_types() if services else node.get_topic_names_and_types()
        types = dict(listing).get(name)
        if types or time.monotonic() >= t_end:
            return list(types or [])
        rclpy.spin_once(node, timeout_sec=0.05)


def _not_on_graph(node, name, seconds, services=False):
    listing = node.get_service_names_and_types() if services else node.get_topic_names_and_types()
    known = sorted(n for n, _ in listing if not _hidden(n))
    what = "service" if services else "topic"
    return BadInput(
        f"{name} is not a {what} on the graph (waited {seconds:g} s); {what}s: {clip(', '.join(known), 300) or 'none'}"
    )


def _type_on_graph(node, name, seconds):
    types = _wait_on_graph(node, name, seconds)
    if not types:
        raise _not_on_graph(node, name, seconds)
    if len(types) > 1:
        raise BadInput(f"{name} has more than one type on the graph ({', '.join(types)}): give the type")
    return types[0]


def subscriber_qos(node, name):
    """The QoS ros2 topic echo picks: reliable and transient-local only if every publisher offers it."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    pubs = node.get_publishers_info_by_topic(name)
    reliable = bool(pubs) and all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in pubs)
    latched = bool(pubs) and all(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in pubs)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def set_fields(msg, values, path=""):
    """Fill a message from a YAML mapping, as ros2 service call does.

    Raises:
        BadInput: an unknown field, or a value of the wrong type (naming the field, the value and the type).
    """
    if values is None:
        return msg
    if not isinstance(values, dict):
        raise BadInput(
            f"the values of {path or type(msg).__name__} must be a YAML mapping "
            f"('{{field: value}}'), got {clip(repr(values), 80)}"
        )
    fields = msg.get_fields_and_field_types()
    for key, value in values.items():
        where = f"{path}.{key}" if path else str(key)
        if key not in fields:
            raise BadInput(f"{type(msg).__name__} has no field {where!r}; fields: {', '.join(fields) or 'none'}")
        current = getattr(msg, key)
        if hasattr(current, "get_fields_and_field_types"):
            set_fields(current, value, where)
            continue
        ftype = fields[key]
        if ftype.startswith("sequence<") or ftype.endswith("]"):
            inner = (
                ftype[len("sequence<") :].split(",")[0].rstrip(">")
                if ftype.startswith("sequence<")
                else ftype.split("[")[0]
            )
            if not isinstance(value, list):
                raise BadInput(f"{where} = {clip(repr(value), 80)}: a list ({ftype}) is required")
            if "/" in inner:
                cls = import_type(inner, "msg")
                value = [set_fields(cls(), v, f"{where}[{k}]") for k, v in enumerate(value)]
            else:
                value = [_basic(inner, v, f"{where}[{k}]") for k, v in enumerate(value)]
        else:
            value = _basic(ftype, value, where)
        try:
            setattr(msg, key, value)
        except (AssertionError, TypeError, ValueError):
            raise BadInput(f"{where} = {clip(repr(value), 80)}: a {ftype} is required") from None
    return msg


_INT_RANGES = {
    f"{s}int{b}": ((0, 2**b - 1) if s else (-(2 ** (b - 1)), 2 ** (b - 1) - 1))
    for s in ("", "u")
    for b in (8, 16, 32, 64)
}
_INT_RANGES.update({"octet": (0, 255), "char": (0, 255)})


def _basic(ftype, value, where):
    """A YAML value for a field of a basic type, checked (rclpy does not check by default) and converted."""

    def bad(what):
        return BadInput(f"{where} = {clip(repr(value), 80)}: {what} is required")

    base = ftype.split("<=")[0]
    if base == "boolean":
        if not isinstance(value, bool):
            raise bad("a boolean (true or false)")
        return value
    if base in ("float", "double"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad(f"a number ({ftype})")
        return float(value)
    if base in _INT_RANGES:
        lo, hi = _INT_RANGES[base]
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise bad(f"an integer {lo}..{hi} ({ftype})")
        return value
    if base in ("string", "wstring"):
        if not isinstance(value, str):
            raise bad(f"a string ({ftype})")
        return value
    if base == "byte":
        if isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 255:
            return bytes([value])
        raise bad("a byte 0..255")
    return value


# ---------------------------------------------------------------------------- param
def _wait(node, future, timeout):
    import rclpy

    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        raise TimeoutError("no reply")
    return future.result()


def _param(node, args):
    from rclpy.parameter import Parameter, get_parameter_value
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(node, args.node)
    if not client.wait_for_services(timeout_sec=WAIT_S):
        print("Node not found", file=sys.stderr)
        return EXIT_FAILED
    if args.verb == "set":
        value = get_parameter_value(string_value=args.value)
        param = Parameter.from_parameter_msg(_param_msg(args.name, value))
        (res,) = _wait(node, client.set_parameters([param]), WAIT_S).results
        if res.successful:
            print("Set parameter successful" + (f": {res.reason}" if res.reason else ""))
            return 0
        print("Setting parameter failed" + (f": {res.reason}" if res.reason else ""), file=sys.stderr)
        return EXIT_FAILED
    if args.verb == "list":
        names = _wait(node, client.list_parameters(), WAIT_S).result.names
        print(f"{args.node}:")
        for n in sorted(names):
            print(f"  {n}")
        return 0
    if args.verb == "get":
        for name, v in zip(args.names, _wait(node, client.get_parameters(args.names), WAIT_S).values):
            label, field = _GET_LABELS.get(v.type, ("Parameter not set.", None))
            print(label if field is None else f"{label} {_plain(getattr(v, field))}")
        return 0
    for d in _wait(node, client.describe_parameters(args.names), WAIT_S).descriptors:
        print(descriptor_text(d))
    return 0


def _param_msg(name, value):
    from rcl_interfaces.msg import Parameter as ParameterMsg

    return ParameterMsg(name=name, value=value)


def _plain(v):
    return list(v) if hasattr(v, "__len__") and not isinstance(v, str) else v


# ---------------------------------------------------------------------------- topic
def _topic_list(node, args):
    _spin_for(node, args.spin_time)
    topics = sorted((n, t) for n, t in node.get_topic_names_and_types() if args.include_hidden_topics or not _hidden(n))
    if args.count_topics:
        print(len(topics))
        return EXIT_OK
    for name, types in topics:
        print(f"{name} [{', '.join(types)}]" if args.show_types else name)
    return EXIT_OK


def _topic_info(node, args):
    name = _topic_name(node, args.topic)
    t0 = time.monotonic()
    type_name = _type_on_graph(node, name, args.spin_time)
    # the counts once the whole graph is gathered: the other participants may come later than the first
    _spin_for(node, args.spin_time - (time.monotonic() - t0))
    pubs, subs = _endpoints(node, name, QUIET_S * 4)
    if not args.verbose:
        print(f"Type: {type_name}")
        print(f"Publisher count: {len(pubs)}")
        print(f"Subscription count: {len(subs)}")
        return EXIT_OK
    print(f"Type: {type_name}\n")
    print(f"Publisher count: {len(pubs)}\n")
    for info in pubs:
        print(info, end="\n\n")
    print(f"Subscription count: {len(subs)}\n")
    for info in subs:
        print(info, end="\n\n")
    return EXIT_OK


QUIET_S = 0.5  # endpoints are counted once nothing changed for this long [s]


def _endpoints(node, name, seconds):
    """The publishers' and subscriptions' endpoint infos of a topic once they stay the same for QUIET_S
    with every endpoint's node named (discovery names an endpoint before its node); at most ``seconds``."""
    import rclpy

    t0 = time.monotonic()
    last, t_change = None, t0
    while True:
        pubs = node.get_publishers_info_by_topic(name)
        subs = node.get_subscriptions_info_by_topic(name)
        now = time.monotonic()
        seen = (len(pubs), len(subs), sorted(i.node_name for i in pubs + subs))
        if seen != last:
            last, t_change = seen, now
        named = not any(n.startswith("_NODE_NAME_UNKNOWN") for n in seen[2])
        if now - t0 >= seconds or (named and now - t_change >= QUIET_S):
            return pubs, subs
        rclpy.spin_once(node, timeout_sec=0.05)


class RateMeter:
    """ros2 topic hz's statistics of the gaps between messages over a window of them."""

    def __init__(self, window=HZ_WINDOW):
        self.window = window
        self.gaps = []  # [ns]
        self.last = None  # the arrival of the last message [ns]
        self.printed = None  # the arrival of the last message reported

    def add(self, t_ns):
        if self.last is not None and t_ns >= self.last:
            self.gaps.append(t_ns - self.last)
            if len(self.gaps) > self.window - 1:
                self.gaps.pop(0)
        self.last = t_ns

    def report(self):
        """'average rate: ...\\n\\tmin: ...' as ros2 topic hz prints it, or None (no new gap since the last)."""
        if not self.gaps or self.last == self.printed:
            return None
        self.printed = self.last
        n = len(self.gaps)
        mean = sum(self.gaps) / n
        rate = 1e9 / mean if mean > 0 else 0.0
        std = math.sqrt(sum((g - mean) ** 2 for g in self.gaps) / n)
        return (
            f"average rate: {rate:.3f}\n\tmin: {min(self.gaps) * 1e-9:.3f}s max: {max(self.gaps) * 1e-9:.3f}s "
            f"std dev: {std * 1e-9:.5f}s window: {n + 1}"
        )


def _topic_hz(node, args):
    import rclpy
    from rclpy.qos import qos_profile_sensor_data

    name = _topic_name(node, args.topic)
    cls = import_type(_type_on_graph(node, name, args.spin_time), "msg")
    meter = RateMeter(args.window)
    node.create_subscription(cls, name, lambda _msg: meter.add(time.monotonic_ns()), qos_profile_sensor_data, raw=True)
    reports, t_next, t_last = 0, time.monotonic() + HZ_PERIOD_S, time.monotonic()
    while rclpy.ok():
        rclpy.spin_once(node, timeout_sec=0.05)
        if meter.last is not None:
            t_last = max(t_last, meter.last * 1e-9)
        if time.monotonic() < t_next:
            continue
        t_next += HZ_PERIOD_S
        text = meter.report()
        if text is not None:
            print(text, flush=True)
            reports += 1
            if args.times and reports >= args.times:
                return EXIT_OK
        elif args.times and time.monotonic() - t_last > WAIT_S:
            print(f"no messages on {name} for {WAIT_S:g} s", file=sys.stderr)
            return EXIT_FAILED
    return EXIT_OK


def _topic_echo(node, args):
    import rclpy

    name = _topic_name(node, args.topic)
    if args.message_type:
        cls = import_type(args.message_type, "msg")
        _wait_on_graph(node, name, args.spin_time)  # the publishers' QoS, when they come in time
    else:
        cls = import_type(_type_on_graph(node, name, args.spin_time), "msg")
    times = 1 if args.once else args.times
    got = []
    node.create_subscription(cls, name, got.append, subscriber_qos(node, name))
    shown, t_last = 0, time.monotonic()
    while rclpy.ok():
        rclpy.spin_once(node, timeout_sec=0.1)
        while shown < len(got):
            print(message_yaml(got[shown], no_arr=args.no_arr))
            print("---", flush=True)
            shown += 1
            t_last = time.monotonic()
            if times and shown >= times:
                return EXIT_OK
        if times and time.monotonic() - t_last > args.timeout:
            print(f"no message on {name} within {args.timeout:g} s", file=sys.stderr)
            return EXIT_FAILED
    return EXIT_OK


# ---------------------------------------------------------------------------- node
def _node_list(node, args):
    _spin_for(node, args.spin_time)
    own = node.get_fully_qualified_name()
    names = sorted({(ns.rstrip("/") + "/" + n) for n, ns in node.get_node_names_and_namespaces()} - {own})
    if not args.all:
        names = [n for n in names if not _hidden(n)]
    if args.count_nodes:
        print(len(names))
        return EXIT_OK
    for n in names:
        print(n)
    return EXIT_OK


# ---------------------------------------------------------------------------- service
def _service_list(node, args):
    _spin_for(node, args.spin_time)
    for name, types in sorted(node.get_service_names_and_types()):
        if not _hidden(name):
            print(f"{name} [{', '.join(types)}]" if args.show_types else name)
    return EXIT_OK


_SHORT_FORM = {"/pause": "std_srvs/srv/SetBool", "/reset": "std_srvs/srv/Trigger"}


def _service_request(node, name, args):
    """(service class, request) from NAME TYPE [YAML] or the short form NAME [true|false]."""
    import yaml

    rest = list(args.args)
    if len(rest) > 2:
        raise BadInput(
            f"service call {name}: at most TYPE and VALUES, got {len(rest)} arguments "
            f"(quote the YAML: '{{data: true}}')"
        )
    if rest and "/" in rest[0]:
        cls = import_type(rest[0], "srv")
        text = rest[1] if len(rest) > 1 else "{}"
        try:
            values = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise BadInput(f"the request {clip(text, 80)!r} is not YAML: {str(exc).splitlines()[0]}") from None
        return cls, set_fields(cls.Request(), values)
    if len(rest) > 1:
        raise BadInput(f"service call {name}: {rest[0]!r} is not a type (pkg/srv/Type)")
    types = _wait_on_graph(node, name, WAIT_S, services=True)
    if not types:
        fallback = [t for suffix, t in _SHORT_FORM.items() if name.endswith(suffix)]
        if not fallback:
            raise _not_on_graph(node, name, WAIT_S, services=True)
        types = fallback
    cls = import_type(types[0], "srv")
    req = cls.Request()
    fields = req.get_fields_and_field_types()
    if list(fields.values()) == ["boolean"]:
        if not rest or rest[0] not in ("true", "false"):
            got = rest[0] if rest else None
            raise BadInput(f"{name} is {types[0]}: give true or false, got {got!r}")
        setattr(req, next(iter(fields)), rest[0] == "true")
    elif rest:
        raise BadInput(
            f"{name} is {types[0]}: give the type and the request as YAML (service call {name} {types[0]} '{{...}}')"
        )
    return cls, req


def _service_call(node, args):
    name = _topic_name(node, args.service, is_service=True)
    cls, req = _service_request(node, name, args)
    cli = node.create_client(cls, name)
    if not cli.wait_for_service(timeout_sec=0.5):
        print("waiting for service to become available...", flush=True)
        if not cli.wait_for_service(timeout_sec=WAIT_S):
            print(f"service {name} not available within {WAIT_S:g} s", file=sys.stderr)
            return EXIT_FAILED
    print(f"requester: making request: {req!r}\n")
    res = _wait(node, cli.call_async(req), WAIT_S)
    print("response:")
    print(f"{res!r}\n")
    return EXIT_FAILED if getattr(res, "success", True) is False else EXIT_OK


# ---------------------------------------------------------------------------- entry
_COMMANDS = {
    ("topic", "list"): _topic_list,
    ("topic", "info"): _topic_info,
    ("topic", "hz"): _topic_hz,
    ("topic", "echo"): _topic_echo,
    ("node", "list"): _node_list,
    ("service", "list"): _service_list,
    ("service", "call"): _service_call,
}


def run(args):
    """Run a param/topic/node/service command; returns the exit code."""
    import rclpy
    from rclpy.node import Node

    rclpy.init()
    # a hidden name (leading _), as the ros2 tool's own node has: node list does not show it
    node = Node(f"_tsm_sim_cli_{os.getpid()}", start_parameter_services=False)
    try:
        if args.command == "param":
            return _param(node, args)
        return _COMMANDS[(args.command, args.verb)](node, args)
    except BadInput as exc:
        print(f"tsm-sim {args.command} {args.verb}: error: {clip(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except TimeoutError:
        print(f"tsm-sim {args.command}: no reply within {WAIT_S:g} s", file=sys.stderr)
        return EXIT_FAILED
    except (KeyboardInterrupt, BrokenPipeError):  # Ctrl-C, or the reader (| head) went away
        return EXIT_OK
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
