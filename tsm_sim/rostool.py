"""``tsm-sim param|topic|service``: the few ``ros2`` command-line verbs an operator needs, for machines
that have ROS 2 from the Python package index (where the ``ros2`` tool is not available).

They call the same services and topics as ``ros2 param set`` (the node's ``set_parameters`` service),
``ros2 param get|describe|list``, ``ros2 topic echo`` and ``ros2 service call``, and print what those
print, so a script written against one works with the other:

    tsm-sim param set /tsm_sim machine.speed_rpm 80.0
    tsm-sim param describe /tsm_sim machine.speed_rpm
    tsm-sim topic echo /tsm/level_counts --once
    tsm-sim service call /tsm_sim/pause true

A value is parsed as YAML, as ``ros2 param set`` does: ``80`` is an integer, ``80.0`` a double.
"""
from __future__ import annotations

import sys
import time

from .cli_common import EXIT_FAILED
WAIT_S = 5.0   # how long to wait for the node or the first message [s]

_TYPE_NAMES = {0: "not set", 1: "boolean", 2: "integer", 3: "double", 4: "string", 5: "byte array",
               6: "boolean array", 7: "integer array", 8: "double array", 9: "string array"}
_GET_LABELS = {1: ("Boolean value is:", "bool_value"), 2: ("Integer value is:", "integer_value"),
               3: ("Double value is:", "double_value"), 4: ("String value is:", "string_value"),
               5: ("Byte values are:", "byte_array_value"), 6: ("Boolean values are:", "bool_array_value"),
               7: ("Integer values are:", "integer_array_value"),
               8: ("Double values are:", "double_array_value"), 9: ("String values are:", "string_array_value")}
TRUNCATE = 128   # sequences longer than this are cut in echo output, as ros2 topic echo does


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
    t = sub.add_parser("topic", help="echo a topic (like ros2 topic echo)")
    tv = t.add_subparsers(dest="verb", required=True, parser_class=parser_class)
    e = tv.add_parser("echo")
    e.add_argument("topic")
    e.add_argument("--once", action="store_true", help="print one message and exit")
    e.add_argument("--no-arr", action="store_true", help="do not print array fields")
    sv = sub.add_parser("service", help="call a service (like ros2 service call)")
    svv = sv.add_subparsers(dest="verb", required=True, parser_class=parser_class)
    c = svv.add_parser("call", help="call /tsm_sim/reset (Trigger) or /tsm_sim/pause (SetBool)")
    c.add_argument("service")
    c.add_argument("data", nargs="?", help="true or false for a SetBool service")


# ---------------------------------------------------------------------------- formatting
def _scalar(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return "''" if v == "" else (f"'{v}'" if v[:1] in "-[{'\":#" or v.strip() != v else v)
    return repr(v) if isinstance(v, float) else str(v)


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
                lines.append(f"{pad}{name}: '<sequence type: {len(v)} values>'")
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
                    lines.extend(f"{pad}  {s[len(pad) + 2:]}" if s.startswith(pad + "  ") else s for s in sub[1:])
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


# ---------------------------------------------------------------------------- commands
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


def _echo(node, args):
    from tsm_msgs_py import contract as tm

    spec = tm.TOPICS.get(args.topic)
    if spec is None:
        known = sorted(tm.TOPICS)
        print(f"tsm-sim topic echo: {args.topic!r} is not a topic of the twin; known: {known}", file=sys.stderr)
        return EXIT_FAILED
    import rclpy
    got = []
    node.create_subscription(spec.msg_class(), spec.name, got.append, tm.qos_profile(spec.name))
    t_end = time.monotonic() + WAIT_S
    shown = 0
    while rclpy.ok():
        rclpy.spin_once(node, timeout_sec=0.1)
        while shown < len(got):
            print(message_yaml(got[shown], no_arr=args.no_arr))
            print("---", flush=True)
            shown += 1
            if args.once:
                return 0
        if args.once and time.monotonic() > t_end:
            print(f"no message on {spec.name} within {WAIT_S:g} s", file=sys.stderr)
            return EXIT_FAILED
    return 0


def _service(node, args):
    from std_srvs.srv import SetBool, Trigger
    name = args.service
    if name.endswith("/pause"):
        if args.data not in ("true", "false"):
            print(f"{name} is std_srvs/srv/SetBool: give true or false, got {args.data!r}", file=sys.stderr)
            return EXIT_FAILED
        cli, req = node.create_client(SetBool, name), SetBool.Request(data=args.data == "true")
    elif name.endswith("/reset"):
        cli, req = node.create_client(Trigger, name), Trigger.Request()
    else:
        print(f"tsm-sim service call: {name!r}: only <node>/reset and <node>/pause are known", file=sys.stderr)
        return EXIT_FAILED
    if not cli.wait_for_service(timeout_sec=WAIT_S):
        print(f"service {name} not available", file=sys.stderr)
        return EXIT_FAILED
    print(f"requester: making request: {type(req).__module__.split('.')[0]}.srv.{type(req).__name__}"
          f"({', '.join(f'{k}={getattr(req, k)!r}' for k in req.get_fields_and_field_types())})\n")
    res = _wait(node, cli.call_async(req), WAIT_S)
    print("response:")
    print(f"{type(res).__module__.split('.')[0]}.srv.{type(res).__name__}("
          f"{', '.join(f'{k}={getattr(res, k)!r}' for k in res.get_fields_and_field_types())})\n")
    return 0 if res.success else EXIT_FAILED


def run(args):
    """Run a param/topic/service command; returns the exit code."""
    import rclpy
    from rclpy.node import Node

    rclpy.init()
    node = Node(f"tsm_sim_cli_{int(time.time() * 1000) % 100000}")
    try:
        if args.command == "param":
            return _param(node, args)
        if args.command == "topic":
            return _echo(node, args)
        return _service(node, args)
    except TimeoutError:
        print(f"tsm-sim {args.command}: no reply within {WAIT_S:g} s", file=sys.stderr)
        return EXIT_FAILED
    except (KeyboardInterrupt, BrokenPipeError):   # Ctrl-C, or the reader (| head) went away
        return 0
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
