"""The `uav-survey` command.

Exit status: 0 success; 2 bad input (scenario, config, arguments: one line
on stderr naming the file, the key and the problem); 3 the planner found no
safe plan (one line: which milestone, why); 1 an internal error (one line;
``--debug`` shows the traceback).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

from daemon.argtypes import non_negative_int

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2
EXIT_NO_PLAN = 3

log = logging.getLogger("uav-survey")


class CliError(Exception):
    """A user-facing failure with an exit status and one line of text."""

    def __init__(self, message: str, status: int = EXIT_BAD_INPUT):
        super().__init__(message)
        self.status = status


def _load(args) -> "object":
    from autonomy.scenario import load_scenario, parse_override, resolve_scenario_path

    overrides = dict(parse_override(s) for s in (getattr(args, "set", None) or []))
    scenario = load_scenario(
        resolve_scenario_path(args.scenario), overrides=overrides, trust_turn_radius=getattr(args, "trust_turn_radius", False)
    )
    for w in scenario.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return scenario


# -- plan ---------------------------------------------------------------------


def _plan_outputs(scenario, plan, plan_time_s: float):
    import numpy as np

    from autonomy import mission

    # The exports carry the mission as flown: sharp corners as turn polygons (role "path").
    # The autopilot's mission (.plan, .waypoints) starts with the run-in "approach" point; the
    # contract's JSON and the GeoJSON describe the survey, which starts at the entry.
    roles = tuple("path" if r == "turn" else r for r in plan.mission_roles)
    flown = mission.waypoints_geodetic(scenario, plan.mission_waypoints_m, tuple("path" if r == "approach" else r for r in roles))
    survey = [w for w, r in zip(flown, roles) if r != "approach"]
    survey_m = plan.mission_waypoints_m[[r != "approach" for r in roles]]
    wps = survey
    ms = [scenario.frame.enu_to_point(m) for m in plan.milestones_m]
    items = mission.mission_items(scenario, flown)
    extra = {
        "scenario": scenario.name,
        "tour_length_greedy_m": plan.tour.greedy_length_m,
        "tour_length_improved_m": plan.tour.improved_length_m,
        "dropped_milestones": list(plan.dropped_milestones),
        "warnings": list(plan.warnings),
    }
    length_m = float(np.linalg.norm(np.diff(survey_m, axis=0), axis=1).sum())
    return {
        "json": mission.dumps(mission.plan_json(wps, ms, length_m, plan_time_s, extra)),
        "plan": mission.dumps(mission.qgc_plan(scenario, items)),
        "waypoints": mission.waypoints_file(items),
        "geojson": mission.dumps(mission.geojson(scenario, wps, ms)),
    }


def cmd_plan(args) -> int:
    from autonomy.mdp import configure
    from sitl.simulate import plan_for

    _check_plan_outputs(args)
    # The tour that flies: with the MDP arbiter the simulator and the daemon plan at the policy's
    # collision-risk threshold unless it is set (autonomy.mdp.configure), and so does this.
    scenario, _, _ = configure(_load(args), tune_planner=True)
    if args.out_dir:
        from daemon.outputs import check_file_name

        check_file_name(scenario.name, "--out-dir: the scenario's name")
    t0 = time.perf_counter()
    plan = plan_for(scenario)
    plan_time_s = time.perf_counter() - t0
    outputs = _plan_outputs(scenario, plan, plan_time_s)
    for w in plan.warnings[len(scenario.warnings):]:
        print(f"warning: {w}", file=sys.stderr)
    from autonomy.takeoff import clear_takeoff_sectors_deg, format_sectors
    from autonomy.world import World

    # Which way the aircraft may stand for take-off (the daemon refuses the others before arming).
    sectors = clear_takeoff_sectors_deg(scenario, World.known_from(scenario), scenario.wind.velocity_enu_mps)
    print(f"{scenario.name}: take-off headings clear of the known buildings (compass, 10 deg steps, in the "
          f"scenario's wind): {format_sectors(sectors)}", file=sys.stderr)
    if args.out_dir:
        out = Path(args.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        suffix = {"json": ".json", "plan": ".plan", "waypoints": ".waypoints", "geojson": ".geojson"}
        for fmt, text in outputs.items():
            (out / f"{scenario.name}{suffix[fmt]}").write_text(text)
        png = out / f"{scenario.name}-plan.png"
        _plot_plan(png, scenario, plan)
        print(
            f"{scenario.name}: {len(plan.milestones_m)} milestones, {len(plan.waypoints_m)} waypoints, "
            f"{plan.length_m:.0f} m, planned in {plan_time_s:.3f} s at collision-risk threshold "
            f"{scenario.planner.collision_risk_threshold:.2f} ({scenario.arbiter} arbiter); wrote {out}/ "
            f"({', '.join(scenario.name + s for s in suffix.values())}, {png.name})"
        )
    text = outputs[args.format]
    if args.output:
        Path(args.output).write_text(text)
    elif not args.out_dir:
        sys.stdout.write(text)
    if args.plot:
        _plot_plan(args.plot, scenario, plan)
    return EXIT_OK


def _check_plan_outputs(args) -> None:
    """Where `plan` will write, checked before it plans (it wrote only after planning)."""
    from daemon.outputs import check_figure_file, check_output_dir, check_output_file

    if args.output:
        check_output_file(args.output, "-o")
    if args.plot:
        check_figure_file(args.plot, "--plot")
    if args.out_dir:
        check_output_dir(args.out_dir, "--out-dir")


def _plot_plan(path, scenario, plan):
    from sitl.plots import plot_plan

    plot_plan(path, scenario, plan)


# -- simulate -----------------------------------------------------------------


def cmd_simulate(args) -> int:
    from autonomy.coverage import flight_report_json
    from sitl.simulate import SimConfig, format_report, run_simulation

    if not (math.isfinite(args.reaction_s) and 0.0 <= args.reaction_s <= 10.0):
        raise CliError("--reaction-s: must be between 0 and 10 seconds")
    if args.plot:  # checked before the flight: matplotlib tells only when it saves
        from daemon.outputs import check_figure_file

        check_figure_file(args.plot, "--plot")
    scenario = _load(args)
    result = run_simulation(scenario, config=SimConfig(seed=args.seed, command_latency_s=args.reaction_s))
    rep = result.report
    if args.json:
        print(flight_report_json({k: v for k, v in rep.items() if k != "decisions"} | {"decisions": rep["decisions"]}))
    else:
        print(format_report(rep, result.wall_time_s))
    if args.plot:
        from sitl.plots import plot_flight

        plot_flight(args.plot, scenario, result)
    return EXIT_OK


def cmd_sweep(args) -> int:
    from sitl.sweep import run_sweep

    return run_sweep(args, None)  # it loads the scenario per sweep point itself


def cmd_feed(args) -> int:
    from sitl.feed_cli import run_feed

    return run_feed(args, _load(args))


# -- bench --------------------------------------------------------------------


def cmd_bench(args) -> int:
    from sitl import bench

    names = [args.name] if args.name else list(bench.BENCHMARKS)
    unknown = [n for n in names if n not in bench.BENCHMARKS]
    if unknown:
        raise CliError(f"bench: unknown benchmark {unknown[0]!r} (have: {', '.join(bench.BENCHMARKS)})")
    from sitl.run import Signalled, restore_signals, stop_on_signals

    # Benchmarks start children (bench daemon: the daemon, in a session of its own): a signal
    # must reach the with/finally that stops them, as in `uav-survey sitl`.
    handlers = stop_on_signals()
    results = {}
    try:
        for name in names:
            results[name] = bench.BENCHMARKS[name]()
            if not args.json:
                print(bench.format_result(name, results[name]))
    except Signalled as e:
        raise CliError(f"bench {name}: interrupted by {e}", status=128 + e.signum) from None
    finally:
        restore_signals(handlers)
    if args.json:
        print(json.dumps(results[names[0]] if len(names) == 1 else results, indent=2))
    return EXIT_OK


# -- wiring -------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse with the contract's error: one line, ``uav-survey plan: <problem> (see uav-survey
    plan --help)``, exit 2 (argparse prints its usage block first).  The subparsers are of this
    class too (add_subparsers makes its parsers of the parent's type)."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: {' '.join(str(message).split())} (see {self.prog} --help)\n")


def _common_arguments(p: argparse.ArgumentParser, top: bool = False) -> None:
    """--debug and -v: on the top parser and, as the README has them after the subcommand too,
    on every subparser (SUPPRESS: a subparser that did not see them keeps the top's values)."""
    kw = {} if top else {"default": argparse.SUPPRESS}
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors", **kw)
    p.add_argument("-v", "--verbose", action="count", help="more logging (-vv: debug)", **({"default": 0} if top else kw))
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sp in dict.fromkeys(action.choices.values()):
                _common_arguments(sp)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="uav-survey", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)

    def scenario_args(p, optional=False):
        if optional:
            p.add_argument("scenario", nargs="?", default=None, help="scenario TOML (default: the built-in dtu-paper)")
        else:
            p.add_argument("scenario", help="scenario TOML, or a built-in name (dtu-paper, wide-834x577)")
        p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override one scenario key")
        p.add_argument("--trust-turn-radius", action="store_true",
                       help="plan with the declared uav.min_turn_radius_m even if the bank limit cannot fly it")

    p = sub.add_parser("plan", help="global plan only")
    scenario_args(p, optional=True)
    p.add_argument("-o", "--output", help="write the plan in --format to this file (default: stdout)")
    p.add_argument("--format", choices=("json", "plan", "waypoints", "geojson"), default="json")
    p.add_argument("--plot", metavar="PNG", help="write a figure of the plan")
    p.add_argument("--out-dir", metavar="DIR", help="write every export and the plot into DIR")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("simulate", help="closed-loop flight in-process on a simulated clock; prints the report")
    scenario_args(p, optional=True)
    p.add_argument("--json", action="store_true", help="print the flight report as JSON")
    p.add_argument("--plot", metavar="PNG", help="write a figure of the flight")
    p.add_argument("--seed", type=non_negative_int, default=0, help="sensor noise seed")
    p.add_argument("--reaction-s", type=float, default=0.0, metavar="S",
                   help="the daemon's reaction time: each step's commands reach the autopilot S seconds of "
                        "flight later (step, upload, read-back, current item), no step in between (default 0)")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("sweep", help="parameter sweep with a progress bar; CSV and plots")
    scenario_args(p, optional=True)
    from sitl.sweep import add_sweep_arguments

    add_sweep_arguments(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("feed", help="simulated obstacle sensor: pose over MAVLink, detections over Zenoh")
    scenario_args(p)
    from sitl.feed_cli import add_feed_arguments

    add_feed_arguments(p)
    p.set_defaults(func=cmd_feed)

    p = sub.add_parser("emulate", help="the ArduPlane-like MAVLink vehicle")
    scenario_args(p)
    from sitl.emulator_cli import add_emulate_arguments, run_emulate

    add_emulate_arguments(p)
    p.set_defaults(func=lambda a: run_emulate(a, _load(a)))

    p = sub.add_parser("run", help="the daemon (what systemd starts)")
    from daemon.entry import add_run_arguments, run_daemon

    add_run_arguments(p)
    p.set_defaults(func=run_daemon)

    p = sub.add_parser("sitl", help="the whole stack: vehicle + feed + daemon; prints the flight report")
    scenario_args(p, optional=True)
    from sitl.run import add_sitl_arguments, run_sitl

    add_sitl_arguments(p)
    p.set_defaults(func=lambda a: run_sitl(a, _load(a)))

    p = sub.add_parser("status", help="follow a vehicle's status over Zenoh")
    from daemon.entry import add_status_arguments, run_status

    add_status_arguments(p)
    p.set_defaults(func=run_status)

    p = sub.add_parser("policy", help="the arbiter's policy: explained (show) or learned anew (train)")
    from sitl.policy_cli import add_policy_arguments, run_policy

    add_policy_arguments(p)
    p.set_defaults(func=run_policy)

    p = sub.add_parser("bench", help="performance benchmarks")
    p.add_argument("name", nargs="?", help="one benchmark (default: all)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
    _common_arguments(ap, top=True)
    return ap


def main(argv: list[str] | None = None) -> int:
    from autonomy.errors import PlanningError
    from autonomy.mdp import PolicyFileError
    from autonomy.scenario import ScenarioError

    ap = build_parser()
    try:
        args, extra = ap.parse_known_args(argv)
        if extra:  # said by the subcommand's parser: the line names the subcommand
            sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
            sub.choices.get(getattr(args, "command", None), ap).error(f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as exc:  # --help (0) or an argument error (2, its one line already printed)
        return exc.code if isinstance(exc.code, int) else EXIT_BAD_INPUT
    # The daemon logs its states, decisions, replans and events at INFO by default: under systemd
    # the journal is the aircraft's record of the flight (warnings alone left no trace of what it
    # decided).  The other subcommands print their results: warnings only, unless asked.
    base = logging.INFO if getattr(args, "command", None) == "run" else logging.WARNING
    logging.basicConfig(level=max(logging.DEBUG, base - 10 * min(args.verbose, 2)),
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except (ScenarioError, PolicyFileError) as exc:
        print(f"uav-survey: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except PlanningError as exc:
        print(f"uav-survey: no safe plan: {exc}", file=sys.stderr)
        return EXIT_NO_PLAN
    except CliError as exc:
        print(f"uav-survey: {exc}", file=sys.stderr)
        return exc.status
    except KeyboardInterrupt:
        print("uav-survey: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return EXIT_OK
    except Exception as exc:  # the last line of defence: one line, never a bare traceback
        if args.debug:
            raise
        print(f"uav-survey: internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    # `python -m daemon.cli` runs this file as __main__: run the imported module's main, so that
    # the CliError the subcommands raise (daemon.cli.CliError) is the class caught there.
    from daemon.cli import main as _main

    sys.exit(_main())
