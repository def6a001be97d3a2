"""`uav-survey policy show|train|compare`: the arbiter's policy explained, learned anew, or compared with the rules.

* ``show [--policy FILE] [--states N] [--all] [--state N]``: the policy in
  words: per state (most visited first) the best action, its value and the
  rules' action there, and the continuous parameters found by policy search;
  ``--state N`` explains the state of a decision whose reason ends with
  ``[mdp state N]`` (every action's value and visits, what the shield forbids).
* ``train [--iterations N] [--population N] [--train N] [--validation N]
  [--workers N] [--seed S] [--max-time S] [--out FILE] [--plot PNG]``:
  rollouts, value iteration and cross-entropy search (see
  :mod:`sitl.policy_train`), with a progress bar; writes the policy file
  (default: the shipped ``autonomy/data/policy-v1.json``) and the learning
  curve.  Reproducible for a seed.
* ``compare [--scenarios N] [--workers N] [--policy FILE] [--json]``: MDP
  vs rules on validation scenarios never used in training.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


# Which actions each option is for: given to another one it is refused (policy show --iterations 5
# showed the policy and said nothing).  Filled by add_policy_arguments: dest -> (flag, actions, default).
_FOR: dict[str, tuple[str, tuple[str, ...], object]] = {}


def add_policy_arguments(parser) -> None:
    from daemon.argtypes import non_negative_int, positive_float, positive_int
    from sitl.policy_train import TrainConfig

    d = TrainConfig()
    parser.add_argument("action", choices=("show", "train", "compare"))

    def option(actions: str, *flags, default=None, **kw):
        # SUPPRESS: an option not given leaves no attribute, so run_policy tells given from default.
        a = parser.add_argument(*flags, default=argparse.SUPPRESS, **kw)
        _FOR[a.dest] = (flags[0], tuple(actions.split("/")), default)

    option("show/compare", "--policy", type=Path, help="policy file to show/compare (default: the shipped one)")
    option("show", "--states", type=positive_int, default=25, help="show: how many states (most visited first)")
    option("show", "--all", action="store_true", default=False, help="show: every state")
    option("show", "--state", dest="state_index", type=int,
           help="show: one state (the N of a decision's '[mdp state N]'): its words and every action")
    option("train", "--iterations", type=non_negative_int, default=d.iterations, help="train: cross-entropy iterations")
    option("train", "--population", type=positive_int, default=d.population, help="train: candidates per iteration")
    option("train", "--train", dest="n_train", type=positive_int, default=d.n_train, help="train: training scenarios")
    option("train", "--validation", dest="n_validation", type=positive_int, default=d.n_validation,
           help="train: validation scenarios")
    option("train", "--repeats", type=positive_int, default=d.model_repeats, help="train: exploration rollouts per scenario")
    option("train/compare", "--workers", type=positive_int, default=d.workers, help="train/compare: parallel simulator processes")
    option("train", "--seed", type=non_negative_int, default=d.seed, help="train: the seed")
    option("train/compare", "--max-time", dest="max_time_s", type=positive_float, default=d.max_time_s,
           help="train/compare: simulated seconds per rollout")
    option("train", "--out", type=Path, help="train: policy file to write (default: the shipped one)")
    option("train", "--plot", type=Path, default=Path("policy-learning-curve.png"), help="train: learning curve PNG")
    option("compare", "--scenarios", type=positive_int, default=100, help="compare: validation scenarios")
    option("train/compare", "--json", action="store_true", default=False, help="compare/train: print the comparison as JSON")


def _options_for_action(args) -> None:
    """Refuse an option given to an action it is not for; set the defaults of the others."""
    from daemon.cli import CliError

    for dest, (flag, actions, default) in _FOR.items():
        if not hasattr(args, dest):
            setattr(args, dest, default)
        elif args.action not in actions:
            raise CliError(f"policy {args.action}: {flag} is for policy {' and '.join(actions)} only")


def _load(args):
    from autonomy.mdp import PolicyFileError, load_policy
    from daemon.cli import CliError

    try:
        return load_policy(args.policy)
    except PolicyFileError as exc:
        raise CliError(str(exc), status=2) from None


def _show(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from autonomy.mdp import RuleArbiter, action_words, decode_state, explain_policy

    pol = _load(args)
    con = Console()
    if args.state_index is not None:
        return _show_state(con, pol, args.state_index)
    meta = pol.meta
    con.print(f"[bold]Arbiter policy[/bold] ({len(pol.q)} states learned from {meta.get('transitions', '?')} decisions, "
              f"seed {meta.get('seed', '?')}, discount {pol.gamma})")
    con.print("Where the policy knows a state too little (fewer visits than min_visits) or its best action beats the "
              "rules' by less than q_margin, the rules decide.")
    rows = explain_policy(pol)
    limit = None if args.all else args.states
    t = Table(show_lines=False)
    for c in ("state", "situation", "best action", "value", "visits", "rules here"):
        t.add_column(c)
    rules = RuleArbiter()
    for r in rows[:limit]:
        rule_a = _rules_action(rules, decode_state(r["state"]))
        best = r["best"]
        t.add_row(str(r["state"]), r["words"], action_words(best) if best else "(too few visits: the rules)",
                  f"{r['value']:.1f}", str(r["visits"]), rule_a.value if rule_a else "-")
    con.print(t)
    con.print("Continuous parameters (policy search): " +
              ", ".join(f"{k} = {v:.3g}" for k, v in sorted(pol.params.items())))
    return 0


def _show_state(con, pol, index: int) -> int:
    """One state: in words, the rules' action, what the shield bans, each learned action's value and visits."""
    from rich.table import Table

    from autonomy.mdp import RuleArbiter, action_words, decode_state, describe_state, state_bans
    from daemon.cli import CliError

    try:
        bins = decode_state(index)
    except ValueError as exc:
        raise CliError(str(exc), status=2) from None
    con.print(f"[bold]state {index}[/bold]: {describe_state(index)}")
    con.print(f"the rules: {action_words(_rules_action(RuleArbiter(), bins))}")
    bans = state_bans(index)
    con.print("the shield forbids: " + (", ".join(action_words(a) for a in bans) if bans else "nothing"))
    q = pol.q.get(index)
    if not q:
        con.print("the policy never saw this state: the rules decide")
        return 0
    best = pol.best(index, [a for a in q if a not in bans])
    t = Table()
    for c in ("action", "value", "visits", ""):
        t.add_column(c)
    for a, v in sorted(q.items(), key=lambda x: -x[1]):
        mark = "best" if best and best[0] is a else ("forbidden" if a in bans else "")
        t.add_row(action_words(a), f"{v:.1f}", str(pol.visits.get(index, {}).get(a, 0)), mark)
    con.print(t)
    if best is None:
        con.print(f"no action has the {pol.param('min_visits'):.0f} visits the table needs here: the rules decide")
    return 0


def _rules_action(rules, bins):
    """The rules' action for a representative Situation of a state's bins."""
    from autonomy.arbiter import Situation

    conflict, closest, miss, kind, dodge, ms_unsafe, risk, survey, fence, done = bins
    s = Situation(conflict=bool(conflict), time_to_closest_s=(2.0, 6.0, 11.0, 20.0)[closest],
                  miss_distance_m=(-1.0, 1.0, 2.0)[miss], buffer_m=3.0,
                  obstacle_kind=("none", "static", "static", "dynamic")[kind], obstacle_tracked=kind >= 2,
                  yaw_dodge_feasible=bool(dodge & 1), pitch_dodge_feasible=bool(dodge & 2),
                  milestone_unsafe=bool(ms_unsafe), all_done=bool(done))
    return rules.decide(s)[0]


def _progress_bar():
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    # On stderr: stdout is the result's (the --json object alone).
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=Console(stderr=True))


def _train(args) -> int:
    from rich.console import Console

    from autonomy.mdp import default_policy_path, policy_to_json
    from sitl.policy_train import TrainConfig, plot_curve, train

    cfg = TrainConfig(seed=args.seed, iterations=args.iterations, population=args.population, n_train=args.n_train,
                      n_validation=args.n_validation, model_repeats=args.repeats, max_time_s=args.max_time_s,
                      workers=args.workers)
    con = Console()
    tasks: dict[str, int] = {}
    with _progress_bar() as bar:
        def progress(stage, done, total):
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total)
            bar.update(tasks[stage], completed=done)

        res = train(cfg, progress=progress, log=bar.console.print)
    out = args.out or Path(str(default_policy_path()))
    out.write_text(policy_to_json(res.policy), encoding="utf-8")
    said = Console(stderr=True, soft_wrap=True) if args.json else con  # stdout holds the JSON alone
    if res.curve:
        plot_curve(res.curve, args.plot)
        said.print(f"learning curve: {args.plot}")
    said.print(f"policy: {out} ({len(res.policy.q)} states)")
    _report(con, res.validation, "validation", args.json, policy=str(out))
    return 0


def _report(con, runs, title, as_json: bool, **extra) -> None:
    """The arbiters' table of ``runs``: rich on the terminal, or one JSON object on stdout."""
    from sitl.policy_train import table

    if as_json:
        print(json.dumps({"table": table(runs), "runs": runs} | extra, default=str))
    else:
        _print_table(con, table(runs), title)


def _print_table(con, rows, title):
    from rich.table import Table

    t = Table(title=title)
    for c in ("arbiter", "scenarios", "collisions", "runs with collision", "clearance viol.", "coverage % mean",
              "median", "mean path m", "completed", "no plan", "score"):
        t.add_column(c)
    for r in rows:
        t.add_row(r["arbiter"], str(r["scenarios"]), str(r["collisions"]), str(r["runs_with_collision"]),
                  str(r["clearance_violations"]), f"{r['coverage_pct']:.1f}", f"{r['coverage_median_pct']:.1f}",
                  f"{r['path_length_m']:.0f}", str(r["completed"]), str(r.get("failed", 0)), f"{r['score']:.1f}")
    con.print(t)


def _compare(args) -> int:
    from rich.console import Console

    from sitl.policy_train import compare

    pol = _load(args)
    con = Console()
    with _progress_bar() as bar:
        task = bar.add_task(f"{args.scenarios} scenarios x 2 arbiters", total=2 * args.scenarios)
        cmp = compare(pol, args.scenarios, args.workers, args.max_time_s, progress=lambda: bar.advance(task))
    _report(con, cmp, f"MDP vs rules on validation scenarios {5000}..{5000 + args.scenarios - 1}", args.json)
    return 0


def run_policy(args) -> int:
    _options_for_action(args)
    return {"show": _show, "train": _train, "compare": _compare}[args.action](args)
