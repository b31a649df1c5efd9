"""``bag`` command line: inspect, play, record and repair ROS 2 MCAP bags.

Examples
--------
::

    python -m cst_ros.bag_cli info runs/demo/demo.mcap
    python -m cst_ros.bag_cli play runs/demo/demo.mcap --rate 2 --topics /joint_states
    python -m cst_ros.bag_cli record -o runs/demo/demo.mcap --exclude '^/parameter_events$'
    python -m cst_ros.bag_cli recover runs/crashed/crashed.mcap runs/crashed/fixed.mcap

Every failure (a file it cannot read, a bag that lacks what is needed) is one line
``cst-ros bag <command>: error: ...`` on stderr and exit code 1, never a traceback; a wrong
command line is exit code 2 (docs/cli.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from datetime import datetime, timezone
from typing import Any

from cst_ros.bag.reader import SERVICE_EVENT_SUFFIX, BagError, bag_info, recover
from cst_ros.cli import CommandError, run_command

__all__ = ["SUBCOMMANDS", "format_check", "format_info", "main"]

Handler = Callable[[argparse.Namespace, list[str]], int]


def _human_size(size: float) -> str:
    if size < 1024:
        return f"{int(size)} B"
    for unit in ("KiB", "MiB", "GiB"):
        size /= 1024
        if size < 1024 or unit == "GiB":
            return f"{size:.1f} {unit}"
    raise AssertionError("unreachable")


def _stamp(ns: int | None) -> str:
    if ns is None:
        return "-"
    moment = datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).astimezone()
    return f"{moment.strftime('%b %d %Y %H:%M:%S.%f')[:-3]} ({ns / 1e9:.3f})"


def format_info(info: dict[str, Any]) -> str:
    """Render :func:`bag_info` output in the layout of ``ros2 bag info``."""
    pad = " " * 19
    lines = [
        f"Files:             {info['path']}",
        f"Bag size:          {_human_size(info['size'])}",
        f"Storage id:        {info['storage_identifier']}",
        f"ROS Distro:        {info['ros_distro'] or 'unknown'}",
        f"Duration:          {info['duration_s']:.3f}s",
        f"Start:             {_stamp(info['start_ns'])}",
        f"End:               {_stamp(info['end_ns'])}",
        f"Messages:          {info['message_count']}",
        f"Chunks:            {info['chunk_count']} ({', '.join(info['compression']) or '-'})",
    ]
    regular = [t for t in info["topics"] if not t["name"].endswith(SERVICE_EVENT_SUFFIX)]
    services = [t for t in info["topics"] if t["name"].endswith(SERVICE_EVENT_SUFFIX)]
    for i, t in enumerate(regular):
        lines.append(
            f"{'Topic information: ' if i == 0 else pad}Topic: {t['name']} | Type: {t['type']} | "
            f"Count: {t['count']} | Serialization Format: {t['serialization_format']}"
        )
    if not regular:
        lines.append("Topic information: ")
    lines.append(f"Services:          {len(services)}")
    for i, t in enumerate(services):
        kind = t["type"][: -len("_Event")] if t["type"].endswith("_Event") else t["type"]
        lines.append(
            f"{'Service information: ' if i == 0 else pad + '  '}"
            f"Service: {t['name'][: -len(SERVICE_EVENT_SUFFIX)]} | Type: {kind} | "
            f"Event Count: {t['count']} | "
            f"Serialization Format: {t['serialization_format']}"
        )
    return "\n".join(lines)


def format_check(result: dict[str, Any]) -> str:
    """Render :func:`cst_ros.bag.counts.check` output: a summary line, the table, problems."""
    from cst_ros.bag.counts import summary_line

    lines = [
        f"{result['path']}: {summary_line(result)}",
        f"{'topic':<44} {'sent':>8} {'recorded':>9}",
    ]
    for topic, row in result["topics"].items():
        note = (
            "  (started before the recorder matched it / the start gate)" if row["early"] else ""
        )
        flag = (
            ""
            if row["sent"] == row["recorded"] or row["early"] and row["recorded"] <= row["sent"]
            else "  <--"
        )
        lines.append(f"{topic:<44} {row['sent']:>8} {row['recorded']:>9}{flag}{note}")
    for topic, f in sorted((result.get("foreign") or {}).items()):
        lines.append(
            f"foreign: {topic}: {f['messages']} more recorded from {f['clients']} client(s) "
            f"not of this run ({f['unrecorded']} answered but not recorded); not counted above"
        )
    for p in result["problems"]:
        lines.append(f"problem: {p}")
    return "\n".join(lines)


def _info_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="the .mcap file")
    parser.add_argument(
        "--json",
        action="store_true",
        help="print the full description (incl. QoS and metadata) as JSON",
    )


def _info(args: argparse.Namespace, _ros_args: list[str]) -> int:
    from cst_ros.bag.counts import recorder_metadata

    info = bag_info(args.bag)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(format_info(info))
    print(
        "CRCs:              not checked (info reads the summary only; `cst-ros bag check` "
        "reads and verifies every chunk)"
    )
    rec = recorder_metadata(info)
    if rec is None:
        print(
            "Recorder:          no cst_ros_recorder record (recorder killed, or another "
            "recorder): loss unknown"
        )
    else:
        lost = rec.get("lost_by_topic") or {}
        print(
            f"Recorder:          {rec.get('messages_received', '?')} received, "
            f"{rec.get('messages_written', '?')} written, {rec.get('messages_lost', '?')} "
            f"lost"
            + (f" ({', '.join(f'{t} {n}' for t, n in sorted(lost.items()))})" if lost else "")
            + (f"; writing stopped early: {rec['write_error']}" if rec.get("write_error") else "")
        )
    return 0


def _check_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="the .mcap file")
    parser.add_argument(
        "--run-id", help="count only reports of this run (default: the first run id found)"
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def _check(args: argparse.Namespace, _ros_args: list[str]) -> int:
    from cst_ros.bag.counts import check

    result = check(args.bag, run_id=args.run_id)
    print(json.dumps(result, indent=1) if args.json else format_check(result))
    return 1 if result["problems"] else 0


def _play_arguments(parser: argparse.ArgumentParser) -> None:
    from cst_ros.bag.player import add_play_arguments  # imports rclpy only when playing

    add_play_arguments(parser)


def _play(args: argparse.Namespace, ros_args: list[str]) -> int:
    from cst_ros.bag.player import run

    return run(args, ros_args)


def _record_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", help="bag file (default runs/<name>/<name>.mcap)")
    parser.add_argument(
        "--name", help="bag name for the default output path (default rosbag2_YYYY_MM_DD-HH_MM_SS)"
    )
    parser.add_argument(
        "--include", metavar="REGEX", help="record only topics matching REGEX (re.search)"
    )
    parser.add_argument("--exclude", metavar="REGEX", help="do not record topics matching REGEX")
    parser.add_argument(
        "--no-services",
        action="store_true",
        help="skip service introspection topics (/_service_event)",
    )
    parser.add_argument(
        "--depth", type=int, help="subscription depth; 0 = keep all (default), n = keep last n"
    )
    parser.add_argument(
        "--compression", choices=("zstd", "lz4", "none"), help="chunk compression (default zstd)"
    )
    parser.add_argument(
        "--chunk-size", type=int, metavar="BYTES", help="uncompressed chunk size (default 786432)"
    )
    parser.add_argument(
        "--flush-interval",
        type=float,
        metavar="SECONDS",
        help="close a chunk after this long so a crash loses at most that much (default 1.0)",
    )


def _record(args: argparse.Namespace, ros_args: list[str]) -> int:
    from cst_ros.bag.recorder import main as record_main

    params = {
        "output": args.output,
        "bag_name": args.name,
        "include": args.include,
        "exclude": args.exclude,
        "depth": args.depth,
        "compression": args.compression,
        "chunk_size": args.chunk_size,
        "flush_interval": args.flush_interval,
        "services": False if args.no_services else None,
    }
    return record_main(["bag_recorder", *ros_args], params, prog="cst-ros bag record")


def _recover_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("src", help="the damaged (e.g. truncated) .mcap file")
    parser.add_argument("dst", help="where to write the repaired bag")
    parser.add_argument("--overwrite", action="store_true", help="replace DST if it exists")


def _recover(args: argparse.Namespace, _ros_args: list[str]) -> int:
    report = recover(args.src, args.dst, overwrite=args.overwrite)
    state = (
        f"truncated ({report['reason']}), {report['lost_bytes']} bytes lost"
        if report["truncated"]
        else "complete"
    )
    print(f"{report['src']}: {state}")
    for skip in report["skipped_chunks"]:
        print(
            f"skipped a corrupt chunk at byte {skip['offset']} ({skip['bytes']} bytes, its "
            f"messages lost): {skip['reason']}; the later chunks are kept"
        )
    print(
        f"wrote {report['dst']}: {report['messages']} messages from {report['chunks']} "
        f"chunks on {len(report['topics'])} topics"
    )
    for topic, count in sorted(report["topics"].items()):
        print(f"  {topic}: {count}")
    return 0


#: name -> (one-line help, add_arguments(parser), run(args, ros_args) -> exit code)
SUBCOMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Handler]] = {
    "info": ("describe a bag like `ros2 bag info`", _info_arguments, _info),
    "play": ("republish a bag with its recorded timing", _play_arguments, _play),
    "record": (
        "record all (selected) topics of the graph until Ctrl-C",
        _record_arguments,
        _record,
    ),
    "recover": (
        "rewrite a truncated (or corrupt) bag into a valid one",
        _recover_arguments,
        _recover,
    ),
    "check": (
        "compare the sent counts of every cst_ros publisher with the bag (exit 1 "
        "unless proven complete)",
        _check_arguments,
        _check,
    ),
    "evaluate": (
        "rebuild a recorded run offline, compare its models, evaluate its policies",
        lambda parser: _evaluate_module().add_arguments(parser),
        lambda args, ros_args: _evaluate_module().run(args, ros_args),
    ),
    "plot": (
        "draw a recorded run: the closed-loop drive, the arms' monitor rewards, chi and pi_tr",
        lambda parser: _plot_module().add_arguments(parser),
        lambda args, ros_args: _plot_module().run(args, ros_args),
    ),
}


def _plot_module():
    from cst_ros import bag_plot  # matplotlib and the core: imported only for `plot`

    return bag_plot


def _evaluate_module():
    from cst_ros import bag_evaluate  # the core library: imported only for `evaluate`

    return bag_evaluate


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cst-ros bag",
        description="Inspect, play, record and repair ROS 2 MCAP bags.",
        epilog="ROS arguments go last, after --ros-args (for play and record).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (help_text, add_arguments, _run) in SUBCOMMANDS.items():
        add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``bag`` command line; return the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args: list[str] = []
    if "--ros-args" in argv:
        cut = argv.index("--ros-args")
        argv, ros_args = argv[:cut], argv[cut:]
    args = _parser().parse_args(argv)

    def body() -> int:
        try:
            return SUBCOMMANDS[args.command][2](args, ros_args)
        except BagError as err:  # what is wrong with the file, in words
            raise CommandError(str(err)) from None

    return run_command(f"cst-ros bag {args.command}", body)


if __name__ == "__main__":
    sys.exit(main())
