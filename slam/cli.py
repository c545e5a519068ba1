"""The ``slamd`` command line: ``run`` a log offline, ``eval`` a trajectory."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import yaml
from tqdm import tqdm

from slam.config import MatcherMethod, SlamConfig, load_config
from slam.errors import ConfigError, SlamError


def _config_from_args(args: argparse.Namespace) -> SlamConfig:
    data: dict[str, Any] = {}
    if args.config:
        try:
            loaded = yaml.safe_load(Path(args.config).read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"--config {args.config}: {exc}") from exc
        if not isinstance(loaded, dict):
            raise ConfigError(f"--config {args.config}: expected a mapping of sections")
        data = loaded

    def put(section: str, key: str, value: object) -> None:
        if value is not None:
            data.setdefault(section, {})[key] = value

    put("matcher", "method", args.matcher)
    put("keyframe", "min_distance_m", args.keyframe_distance)
    put("keyframe", "min_angle_deg", args.keyframe_angle)
    put("noise", "max_range_m", args.max_range)
    put("grid", "resolution_m", args.resolution)
    if args.no_loop_closure:
        put("loop_closure", "enabled", False)
    return load_config(data)


def _cmd_run(args: argparse.Namespace) -> int:
    from slam.io.carmen import read_carmen
    from slam.offline import run_records, write_outputs

    config = _config_from_args(args)
    records = read_carmen(args.log)
    with tqdm(total=len(records), unit="scan", disable=args.quiet, file=sys.stderr) as bar:
        session, summary = run_records(records, config, on_scan=lambda: bar.update())
    paths = write_outputs(session, summary, Path(args.out))
    s = summary
    print(
        f"{s.scans} scans, {s.nodes} nodes, loop closures {s.loops_accepted} accepted of "
        f"{s.loops_proposed} proposed; {s.wall_time_s:.1f} s for {s.data_duration_s:.0f} s "
        f"of data (real-time factor {s.real_time_factor:.1f}x)"
    )
    for name, path in paths.items():
        print(f"{name:>10}: {path}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from slam.eval.relations import evaluate_relations
    from slam.io.relations import read_relations
    from slam.io.tum import read_tum

    traj = read_tum(args.trajectory)
    score = evaluate_relations(traj.stamps, traj.poses2d(), read_relations(args.relations))
    if args.json:
        print(json.dumps(score.to_dict(), indent=2))
    else:
        print(score.format_table())
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    """The library's subcommands (``run``, ``eval``); the service adds its own beside them."""
    run = sub.add_parser("run", help="run 2D SLAM on a CARMEN log (.clf, .bz2, .gz)")
    run.add_argument("log", help="CARMEN log file")
    run.add_argument("--out", required=True, help="output directory")
    run.add_argument("--config", help="YAML/JSON file with SlamConfig sections")
    run.add_argument("--matcher", choices=[m.value for m in MatcherMethod])
    run.add_argument("--keyframe-distance", type=float, metavar="M")
    run.add_argument("--keyframe-angle", type=float, metavar="DEG")
    run.add_argument("--max-range", type=float, metavar="M")
    run.add_argument("--resolution", type=float, metavar="M", help="occupancy grid cell size")
    run.add_argument("--no-loop-closure", action="store_true")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.set_defaults(func=_cmd_run)

    ev = sub.add_parser("eval", help="score a TUM trajectory against benchmark relations")
    ev.add_argument("trajectory", help="TUM trajectory file")
    ev.add_argument("--relations", required=True, help="Freiburg benchmark .relations file")
    ev.add_argument("--json", action="store_true")
    ev.set_defaults(func=_cmd_eval)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="slamd", description=__doc__)
    add_commands(parser.add_subparsers(dest="command", required=True))
    return parser


def run_command(args: argparse.Namespace) -> int:
    """Run the chosen subcommand; a SlamError or OSError is printed and gives exit code 1."""
    try:
        return int(args.func(args))
    except (SlamError, OSError) as exc:
        print(f"slamd: error: {exc}", file=sys.stderr)
        return 1


def main(argv: list[str] | None = None) -> int:
    return run_command(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
