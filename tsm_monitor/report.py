"""The offline report of a recording: screening efficiency (paper Eq. 23-24) from an MCAP file.

``tsm-monitor report FILE.mcap [--json PATH] [--plots DIR] [--window S]`` reads /tsm/level_counts
straight from the file (no ROS graph: the mcap reader and rclpy's CDR deserialiser), feeds each table
with its simulated time (the counts' padding stamp) to the same EfficiencyTracker the live monitor uses,
prints the table, and optionally writes JSON and PNG plots. The live and the offline numbers are
therefore the same. A file left by a killed recorder is read up to its last complete chunk.

The file is checked whole before any number is printed: chunk CRCs, the data section's and the
summary's CRC, every record's length, the summary's statistics against the data (tsm_monitor.mcap_io).
A corrupt file, or a counts message that does not decode, gives exit 2 and one line naming the offset
(and the topic); never a number from damaged data. A recording with a gap (a publisher's sequence
numbers jump) or cut short by a killed recorder is reported incomplete, with the missing time range
(``complete: false``, ``gaps``, ``truncated_at`` in the JSON).

Exit codes: 0, or 2 with one line on stderr for bad input (missing file, not an MCAP, corrupt, no counts).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

from tsm_msgs_py import contract as tm

from . import mcap_io
from .efficiency import COUNTING, DEFAULT_COUNTING, DEFAULT_WINDOW_S, EfficiencyTracker, format_table


class ReportError(Exception):
    """Bad input for the report (one line for the user)."""


def read_tracker(path, topic=tm.TOPIC_LEVEL_COUNTS, window_s=DEFAULT_WINDOW_S, counting=DEFAULT_COUNTING):
    """Feed the counts recorded on ``topic`` into an EfficiencyTracker, in file (= arrival) order.

    The whole file is read and checked (tsm_monitor.mcap_io: CRCs, record lengths, summary) before the
    tracker is returned, so a corrupt file never gives numbers.

    Args:
        path: the .mcap file. topic: the level_counts topic. window_s: window W [s] of the windowed c.
        counting: the reading (tsm_monitor.efficiency.EfficiencyTracker).
    Returns:
        (tracker, contents): the tracker after the last table; mcap_io.McapContents (message counts,
        gaps, truncation).
    Raises:
        ReportError: missing file, not an MCAP, corrupt, a counts message that does not decode (its
        topic and offset), or no counts on the topic.
    """
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import UInt32MultiArray

    from tsm_msgs_py.convert import counts_stamp, msg_to_counts

    contents = mcap_io.McapContents()
    tracker = EfficiencyTracker(window_s=window_s, counting=counting)
    try:
        for _, ch, msg in mcap_io.iter_messages(path, topics=[topic], contents=contents):
            try:
                m = deserialize_message(bytes(msg.data), UInt32MultiArray)
                t = counts_stamp(m)
                t = msg.publish_time * 1e-9 if t is None else t
                counts = msg_to_counts(m)
                if not math.isfinite(t):
                    raise ValueError(f"time {t!r}")
                tracker.add(t, counts)
            except Exception as exc:  # whatever the decoder or the tracker makes of a bad message
                raise ReportError(
                    f"{path}: {ch.topic} message at {contents.where}: cannot decode: {type(exc).__name__}: {exc}"[:400]
                ) from None
    except mcap_io.McapInputError as exc:
        raise ReportError(str(exc)) from None
    if not tracker.points:
        raise ReportError(
            f"no {topic} messages in {path} (recorded: {', '.join(sorted(contents.counts)) or 'nothing'})"
        )
    return tracker, contents


def problems(contents) -> list:
    """One line per reason the recording is incomplete: a cut-short file, gaps in a topic."""
    out = []
    if contents.truncated:
        out.append(
            f"the file was not finished (recorder killed?): it ends inside a record at offset "
            f"{contents.truncated_at}; read up to its last complete chunk"
        )
    for g in contents.gaps:
        out.append(
            f"{g.topic}: {g.missing} message(s) missing (sequence {g.first}..{g.last}) between "
            f"t = {g.after_ns * 1e-9:.3f} s and {g.before_ns * 1e-9:.3f} s"
        )
    return out


def _num(x):
    """float for JSON, NaN -> None (null)."""
    x = float(x)
    return None if math.isnan(x) else x


def summary(tracker, contents, path) -> dict:
    """The report as a JSON-ready dict (c in %, times in simulated seconds, NaN as null).

    ``end_s`` is the last log_time in the file [s]; gaps' times are log times [s] (simulated time in a
    recording on simulated time)."""
    p, last = tracker.points[-1], tracker.tables[-1]
    levels = []
    for k in range(len(last)):
        levels.append(
            dict(
                level=k + 1,
                sorted=int(last[k, tm.COUNT_SORTED]),
                gangue=int(last[k, tm.COUNT_GANGUE]),
                efficiency=_num(p.c_i[k]),
                efficiency_window=_num(p.c_i_window[k]),
                present=int(last[k, tm.COUNT_PRESENT]),
                passed=int(last[k, tm.COUNT_PASSED]),
                sift_rate=_num(p.sift_rate[k]),
                **(
                    {}
                    if last.shape[1] <= tm.COUNT_PRESENT_GANGUE
                    else dict(
                        present_sorted=int(last[k, tm.COUNT_PRESENT_SORTED]),
                        present_gangue=int(last[k, tm.COUNT_PRESENT_GANGUE]),
                    )
                ),
            )
        )
    pts = tracker.points
    series = dict(
        t=[q.t for q in pts],
        c=[_num(q.c) for q in pts],
        c_window=[_num(q.c_window) for q in pts],
        c_i=[[_num(v) for v in q.c_i] for q in pts],
        c_i_window=[[_num(v) for v in q.c_i_window] for q in pts],
    )
    return dict(
        file=str(path),
        counting=tracker.counting,
        efficiency=_num(p.c),
        efficiency_window=_num(p.c_window),
        window_s=tracker.window_s,
        sim_time=p.t,
        steady_since=_num(tracker.steady_since()),
        levels=levels,
        series=series,
        messages=dict(sorted(contents.counts.items())),
        complete=not (contents.truncated or contents.gaps),
        truncated_at=contents.truncated_at,
        gaps=[
            dict(topic=g.topic, missing=g.missing, after_s=g.after_ns * 1e-9, before_s=g.before_ns * 1e-9)
            for g in contents.gaps
        ],
        end_s=max(contents.last_log_ns.values(), default=0) * 1e-9,
    )


def _plot_efficiency(plt, tracker, t):
    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    ax.plot(t, [p.c for p in tracker.points], "k-", lw=2.0, label="c cumulative")
    ax.plot(t, [p.c_window for p in tracker.points], "k--", lw=1.2, label=f"c over {tracker.window_s:g} s")
    ax.set(xlabel="simulated time [s]", ylabel="efficiency c [%]", ylim=(0, 105), title="screening efficiency")
    ax.grid(alpha=0.3)
    ax.legend()
    return fig


def _plot_levels(plt, tracker, t, colors):
    ci = np.array([p.c_i for p in tracker.points])  # (N, M) [%], NaN until a level has data
    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    for k in range(ci.shape[1]):
        ax.plot(t, ci[:, k], color=colors[k], label=f"c_{k + 1}")
    ax.set(xlabel="simulated time [s]", ylabel="c_i [%]", ylim=(0, 105), title="efficiency per level")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def _plot_counts(plt, tracker, t, colors):
    tables = np.array(tracker.tables)  # (N, M, 4)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True, sharex=True)
    for k in range(tables.shape[1]):
        a1.plot(t, tables[:, k, tm.COUNT_SORTED], color=colors[k], label=f"level {k + 1}")
        a2.plot(t, tables[:, k, tm.COUNT_GANGUE], color=colors[k], label=f"level {k + 1}")
    a1.set(xlabel="simulated time [s]", ylabel="particles (cumulative)", title="sorted")
    a2.set(xlabel="simulated time [s]", title="gangue")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    return fig


def write_plots(tracker, directory, title=""):
    """PNG plots into ``directory`` (created): efficiency.png (c cumulative and windowed),
    efficiency_levels.png (c_i per level) and counts.png (sorted and gangue per level), all vs t [s].

    Returns:
        the paths written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(directory, exist_ok=True)
    t = np.array([p.t for p in tracker.points])
    colors = plt.cm.viridis(np.linspace(0, 0.9, len(tracker.tables[-1])))
    figures = {
        "efficiency.png": _plot_efficiency(plt, tracker, t),
        "efficiency_levels.png": _plot_levels(plt, tracker, t, colors),
        "counts.png": _plot_counts(plt, tracker, t, colors),
    }
    paths = []
    for name, fig in figures.items():
        if title:
            fig.suptitle(title)
        paths.append(os.path.join(directory, name))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


def build_parser(prog="tsm-monitor report"):
    p = argparse.ArgumentParser(
        prog=prog,
        description="Screening efficiency of an MCAP recording (paper Eq. 23-24), from its /tsm/level_counts.",
    )
    p.add_argument("file", help="the .mcap recording")
    p.add_argument("--json", metavar="PATH", help="write the report as JSON")
    p.add_argument("--plots", metavar="DIR", help="write PNG plots of c(t), c_i(t) and the counts here")
    p.add_argument(
        "--window",
        type=float,
        default=DEFAULT_WINDOW_S,
        metavar="S",
        help=f"window of the windowed efficiency [simulated s] (default {DEFAULT_WINDOW_S:g}, "
        f"tsm-monitor's default; give the monitor's --window, or the scene's solver.window_s "
        f"for a tsm-twin run, to get its numbers)",
    )
    p.add_argument("--topic", default=tm.TOPIC_LEVEL_COUNTS, help="the level counts topic")
    p.add_argument(
        "--counting",
        choices=COUNTING,
        default=DEFAULT_COUNTING,
        help=f"which particles c counts at a level (tsm_sim.counting; default {DEFAULT_COUNTING}, the "
        f"scene's default solver.counting)",
    )
    return p


def main(argv=None) -> int:
    """tsm-monitor report: 0, or 2 with one line on stderr for bad input."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if not (args.window > 0 and math.isfinite(args.window)):
            raise ReportError(f"--window must be a positive number of seconds, got {args.window:g}")
        tracker, contents = read_tracker(args.file, args.topic, args.window, args.counting)
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(summary(tracker, contents, args.file), fh, indent=1, allow_nan=False)
        plots = write_plots(tracker, args.plots, os.path.basename(args.file)) if args.plots else []
    except ReportError as exc:
        print(f"tsm-monitor report: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # --json / --plots not writable
        print(f"tsm-monitor report: cannot write {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 2
    print(format_table(tracker))
    issues = problems(contents)
    if issues:
        print(f"incomplete: {args.file} (read up to t = {tracker.points[-1].t:.3f} s of the counts):")
        for line in issues:
            print(f"  {line}")
    for path in ([args.json] if args.json else []) + plots:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
