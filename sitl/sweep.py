"""`uav-survey sweep`: parameter sweeps over the closed-loop simulator.

``uav-survey sweep SCENARIO --set KEY=A:B:STEP [--set KEY=VALUE ...] [--runs N] [-o DIR]``

Exactly one ``--set`` value of the form ``A:B:STEP`` (three numbers) is the
swept key; every other ``--set`` is a plain override applied to every run.
Run ``r`` of a point uses ``planner.seed = base + r`` and sensor seed ``r``,
so a point's runs differ in their samples, clustering and sensor noise.

The scenario is loaded again here from ``args.scenario`` for every point (the
swept value is an override like any other), so the ``scenario`` argument of
:func:`run_sweep` is not used; the parser's ``--set`` is renamed to
``sweep_set`` by :func:`add_sweep_arguments` so that the CLI's generic loader
does not try to apply ``A:B:STEP`` as a plain value.

Runs go to worker processes (``--jobs``, 2 by default) with a progress bar;
the output directory gets ``sweep.csv`` (one row per run: swept key and value,
run, seed, every scalar field of the flight report, error if the run failed)
and the paper's figures as PNG, those that the swept key calls for:

* ``planner.collision_risk_threshold``: ``area-vs-threshold.png`` (area
  surveyed vs threshold, with the separations) and ``separation-vs-time.png``
  (separation from the nearest obstacle over time since the entry, one line
  per threshold, the mean over its runs: the paper's figure);
* ``planner.milestones``: ``milestones.png`` (area surveyed and path length vs
  milestone count) and ``tradeoff.png`` (area vs path length);
* any other key: ``area-vs-<key>.png``.
"""

from __future__ import annotations

import csv
import json
import math
import re
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from daemon.argtypes import positive_int

# A value of three ':'-separated parts is a range, numbers or not: "1:e:1" or "0:nan:1" is a
# bad range (refused, naming the key), not a plain string override.
_RANGE = re.compile(r"^\s*([^=]+?)\s*=([^:]*):([^:]*):([^:]*)$")
# At most this many runs (swept values x --runs) in one sweep: ~1-10 s each on two workers, a
# thousand is an afternoon; more is a typo in A:B:STEP (0:1:1e-6 asks for a million).
MAX_SWEEP_RUNS = 1000

# Scalar report fields written to the CSV, in this order (the report's dicts are flattened).
REPORT_FIELDS = (
    "completed", "coverage_fraction", "path_length_m", "flight_time_s", "min_separation_m", "collisions",
    "clearance_violations", "fence_breaches", "replans_speed", "replans_local", "replans_global", "plan_time_s",
    "milestones_visited", "milestones_unsafe", "milestones_total", "planned_length_m", "wall_time_s",
    "min_building_separation_m",
)
# Per-run time averages over the survey (from the entry), written after the report's fields: the
# paper's separation figure is the average distance from the obstacles during the mission.
SERIES_FIELDS = ("mean_separation_m", "mean_building_separation_m")


def add_sweep_arguments(parser) -> None:
    # The generic scenario loader of daemon.cli applies every --set; the swept one (A:B:STEP) is no
    # plain value, so this command keeps its --set values to itself (see the module docstring).
    for action in parser._actions:  # argparse has no public way to re-point an added option
        if "--set" in action.option_strings:
            action.dest = "sweep_set"
    parser.add_argument("--runs", type=positive_int, default=1, help="runs per swept value (seeds base .. base+N-1)")
    parser.add_argument("-o", "--out", default="sweep-out", help="output directory (CSV and PNG figures)")
    parser.add_argument("--jobs", type=positive_int, default=2, help="worker processes")


@dataclass(frozen=True)
class SweepSpec:
    key: str
    values: tuple[float, ...]
    overrides: tuple[tuple[str, object], ...]  # plain --set values, applied to every run


def _range_numbers(key: str, parts) -> tuple[float, float, float]:
    from autonomy.scenario import ScenarioError

    text = ":".join(p.strip() for p in parts)
    try:
        a, b, step = (float(p) for p in parts)
    except ValueError:
        raise ScenarioError("--set", key, f"expected A:B:STEP, three numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in (a, b, step)):
        raise ScenarioError("--set", key, f"A:B:STEP must be finite numbers, got {text!r}")
    if step <= 0 or b < a:
        raise ScenarioError("--set", key, f"expected A:B:STEP with A <= B and STEP > 0, got {text!r}")
    return a, b, step


def parse_sweep_sets(sets, runs: int = 1) -> SweepSpec:
    """Split ``--set`` strings into the swept key (A:B:STEP, inclusive of B) and plain overrides;
    at most MAX_SWEEP_RUNS values x ``runs``."""
    from autonomy.scenario import ScenarioError, parse_override

    key, values, plain = None, None, []
    for s in sets or []:
        m = _RANGE.match(s)
        if m is None:
            plain.append(parse_override(s))
            continue
        if key is not None:
            raise ScenarioError("--set", s, f"only one swept key per sweep (already sweeping {key})")
        key = m.group(1).strip()
        a, b, step = _range_numbers(key, m.groups()[1:])
        span = (b - a) / step  # inf for 0:1e308:1e-300
        n = math.floor(span + 1e-9) + 1 if math.isfinite(span) else math.inf
        if n * runs > MAX_SWEEP_RUNS:  # before the values are made: 0:1e12:1 would fill the memory
            raise ScenarioError("--set", key, f"{n} values x {runs} runs = {n * runs} runs; at most "
                                f"{MAX_SWEEP_RUNS} in one sweep (a larger STEP or fewer --runs)")
        vals = [round(a + i * step, 10) for i in range(n)]
        if all(float(v).is_integer() for v in (a, b, step)):
            vals = [int(v) for v in vals]
        values = tuple(vals)
    if key is None:
        raise ScenarioError("--set", "-", "sweep needs one --set KEY=A:B:STEP")
    return SweepSpec(key, values, tuple(plain))


def fly_one(job: dict) -> dict:
    """Worker: load (or generate) a scenario, simulate it, return a flat row (never raises).

    ``job``: either ``scenario`` (path or built-in name) with ``overrides`` (dict), or
    ``random_seed`` (sitl.scenario_gen); ``sensor_seed``; ``keep_series`` to return
    times_s / separation_m too.
    """
    import time

    from autonomy.errors import PlanningError
    from sitl.simulate import SimConfig, run_simulation

    row = {k: job.get(k) for k in ("key", "value", "run", "seed", "random_seed") if k in job}
    t0 = time.perf_counter()
    try:
        if "random_seed" in job:
            from sitl.scenario_gen import random_scenario

            scenario = random_scenario(int(job["random_seed"]))
        else:
            from autonomy.scenario import load_scenario, resolve_scenario_path

            scenario = load_scenario(resolve_scenario_path(job["scenario"]), overrides=job.get("overrides") or {})
        res = run_simulation(scenario, config=SimConfig(seed=int(job.get("sensor_seed", 0))))
    except PlanningError as exc:
        row.update(error=f"{type(exc).__name__}: {exc}", wall_time_s=time.perf_counter() - t0)
        return row
    rep = res.report
    for k in REPORT_FIELDS:
        if k.startswith("replans_"):
            row[k] = rep["replans"][k.split("_", 1)[1]]
        elif k == "wall_time_s":
            row[k] = res.wall_time_s
        else:
            row[k] = rep.get(k)
    row["error"] = ""
    sep = np.asarray(res.separation_m, float)
    # building_separation_m runs from take-off; its last len(sep) samples are the survey's.
    building = np.asarray(res.building_separation_m, float)[len(res.building_separation_m) - len(sep):]
    row["mean_separation_m"] = float(np.mean(sep)) if len(sep) and np.all(np.isfinite(sep)) else None  # no obstacle: none
    row["mean_building_separation_m"] = float(np.mean(building)) if len(building) and np.all(np.isfinite(building)) else None
    if job.get("keep_series"):
        row["times_s"] = res.times_s
        row["separation_m"] = res.separation_m
    return row


def run_jobs(jobs: list[dict], workers: int = 2, progress_label: str = "simulating") -> list[dict]:
    """Run ``fly_one`` over jobs in worker processes with a rich progress bar; rows in job order."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    rows: list[dict | None] = [None] * len(jobs)
    ctx = get_context("spawn")  # no fork of a process that may hold threads (zenoh, rich)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  transient=False) as bar:
        task = bar.add_task(progress_label, total=len(jobs))
        if workers <= 1:
            for i, j in enumerate(jobs):
                rows[i] = fly_one(j)
                bar.advance(task)
        else:
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
                futs = {pool.submit(fly_one, j): i for i, j in enumerate(jobs)}
                for f in as_completed(futs):
                    rows[futs[f]] = f.result()
                    bar.advance(task)
    return rows  # type: ignore[return-value]


def sweep_jobs(scenario: str, spec: SweepSpec, runs: int, base_seed: int) -> list[dict]:
    jobs = []
    plain = dict(spec.overrides)
    for v in spec.values:
        for r in range(runs):
            seed = base_seed + r
            ov = dict(plain)
            ov[spec.key] = v
            ov.setdefault("planner.seed", seed)
            jobs.append({"scenario": scenario, "overrides": ov, "key": spec.key, "value": v, "run": r,
                         "seed": ov["planner.seed"], "sensor_seed": r, "keep_series": True})
    return jobs


def write_csv(path: Path, rows: list[dict]) -> None:
    cols = ["key", "value", "run", "seed", *REPORT_FIELDS, *SERIES_FIELDS, "error"]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in cols})


def _by_value(rows, field):
    """Per swept value (sorted): mean, min, max of ``field`` over the runs that flew."""
    vals = sorted({r["value"] for r in rows})
    out = []
    for v in vals:
        xs = [float(r[field]) for r in rows if r["value"] == v and not r.get("error") and r.get(field) is not None]
        out.append((v, float(np.mean(xs)) if xs else math.nan, min(xs, default=math.nan), max(xs, default=math.nan)))
    return np.array(out, float).reshape(-1, 4)


def mean_separation_series(rows, dt_s: float = 0.1) -> tuple[np.ndarray, np.ndarray, int]:
    """The separation from the nearest obstacle over time since the entry, averaged over the runs
    that have a series (the paper's Fig. "average distance of separation ... during the course of
    the mission"): (t [s], mean separation [m], runs).  At each time only the runs still flying
    count, and the curve ends where fewer than half of them are."""
    runs = [(np.asarray(r["times_s"], float) - float(r["times_s"][0]), np.asarray(r["separation_m"], float))
            for r in rows if not r.get("error") and r.get("times_s") is not None and len(r["times_s"]) > 1]
    if not runs:
        return np.zeros(0), np.zeros(0), 0
    end = float(np.median([t[-1] for t, _ in runs]))
    grid = np.arange(0.0, end + 1e-9, dt_s)
    stack = np.full((len(runs), len(grid)), np.nan)
    for k, (t, sep) in enumerate(runs):
        alive = grid <= t[-1]
        stack[k, alive] = np.interp(grid[alive], t, sep)
    n_alive = np.sum(np.isfinite(stack), axis=0)
    keep = n_alive * 2 >= len(runs)
    mean = np.nansum(stack, axis=0)[keep] / n_alive[keep]
    return grid[keep], mean, len(runs)


def write_figures(out: Path, key: str, rows: list[dict]) -> list[Path]:
    """The paper's figures for the swept key (see the module docstring); returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    short = key.split(".")[-1]

    def errbar(ax, stats, label, color):
        ax.plot(stats[:, 0], stats[:, 1], "o-", color=color, label=label)
        ax.fill_between(stats[:, 0], stats[:, 2], stats[:, 3], color=color, alpha=0.2)

    area = _by_value(rows, "coverage_fraction")
    area[:, 1:] *= 100.0
    if key == "planner.collision_risk_threshold":
        fig, ax = plt.subplots(figsize=(6, 4))
        errbar(ax, area, "coverage (mean, min-max over runs)", "tab:blue")
        sep = _by_value(rows, "min_separation_m")
        ax2 = ax.twinx()
        ax2.plot(sep[:, 0], sep[:, 1], "s--", color="tab:red", label="min separation, any obstacle (mean)")
        # The aircraft that come at the UAV set the overall minimum wherever the tour runs; the
        # buildings' is what the threshold moves.
        bsep = _by_value(rows, "min_building_separation_m")
        ax2.plot(bsep[:, 0], bsep[:, 1], "^-", color="tab:purple", label="min separation from buildings (mean)")
        msep = _by_value(rows, "mean_separation_m")
        ax2.plot(msep[:, 0], msep[:, 1], "v:", color="tab:brown", label="time-averaged separation (mean)")
        ax2.set_ylabel("separation [m]", color="tab:red")
        ax2.legend(loc="upper left", fontsize=7)
        ax.set_xlabel("collision-risk threshold")
        ax.set_ylabel("area surveyed [% of fence]")
        ax.set_title("Area surveyed vs collision-risk threshold")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
        p = out / "area-vs-threshold.png"
        fig.tight_layout()
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)
        fig, ax = plt.subplots(figsize=(7, 4))
        cmap = plt.get_cmap("viridis")
        values = sorted({r["value"] for r in rows})
        for k, v in enumerate(values):
            t, mean, n = mean_separation_series([r for r in rows if r["value"] == v])
            if n:
                ax.plot(t, mean, color=cmap(k / max(1, len(values) - 1)), lw=1.0,
                        label=f"threshold {v:g} ({n} runs, time mean {float(np.mean(mean)):.0f} m)")
        ax.axhline(3.0, color="k", ls=":", lw=0.8)
        ax.set_xlabel("time since entry [s]")
        ax.set_ylabel("separation from nearest obstacle [m]")
        ax.set_title("Separation over time, mean over the runs of each threshold")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
        p = out / "separation-vs-time.png"
        fig.tight_layout()
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)
    elif key == "planner.milestones":
        length = _by_value(rows, "path_length_m")
        fig, ax = plt.subplots(figsize=(6, 4))
        errbar(ax, area, "area surveyed", "tab:blue")
        ax.set_xlabel("milestones K")
        ax.set_ylabel("area surveyed [% of fence]", color="tab:blue")
        ax2 = ax.twinx()
        ax2.plot(length[:, 0], length[:, 1], "s--", color="tab:orange", label="path length")
        ax2.set_ylabel("path flown [m]", color="tab:orange")
        ax.set_title("Area surveyed and path length vs milestone count")
        ax.grid(alpha=0.3)
        p = out / "milestones.png"
        fig.tight_layout()
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(length[:, 1], area[:, 1], "o-")
        for v, x, y in zip(area[:, 0], length[:, 1], area[:, 1]):
            ax.annotate(f"K={v:g}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
        ax.set_xlabel("path flown [m]")
        ax.set_ylabel("area surveyed [% of fence]")
        ax.set_title("Coverage vs path length trade-off")
        ax.grid(alpha=0.3)
        p = out / "tradeoff.png"
        fig.tight_layout()
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)
    else:
        fig, ax = plt.subplots(figsize=(6, 4))
        errbar(ax, area, "area surveyed", "tab:blue")
        ax.set_xlabel(key)
        ax.set_ylabel("area surveyed [% of fence]")
        ax.grid(alpha=0.3)
        p = out / f"area-vs-{short}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)
    return written


TREND_FIELDS = ("coverage_fraction", "min_separation_m", "min_building_separation_m", "mean_separation_m",
                "mean_building_separation_m")


def trend(rows: list[dict], field: str, n_boot: int = 2000, seed: int = 0) -> dict | None:
    """How ``field`` moves with the swept value over every flown run: the least-squares slope
    [field units per unit of the swept value] with a 95% bootstrap interval (runs resampled),
    and Spearman's rank correlation with its p-value.  None with fewer than 3 values or runs."""
    from scipy.stats import spearmanr

    def number(v):  # run rows hold floats; rows read back from sweep.csv hold strings ("" when absent)
        try:
            x = float(v)
        except (TypeError, ValueError):
            return None
        return x if math.isfinite(x) else None

    pts = [(float(r["value"]), number(r.get(field))) for r in rows if not r.get("error")]
    pts = [(x, y) for x, y in pts if y is not None]
    if len(pts) < 3 or len({x for x, _ in pts}) < 3:
        return None
    x, y = np.array(pts).T
    slope = float(np.polyfit(x, y, 1)[0])
    rng = np.random.default_rng(seed)
    boot = []
    for _ in range(n_boot):
        k = rng.integers(0, len(x), len(x))
        if np.ptp(x[k]) > 0:
            boot.append(np.polyfit(x[k], y[k], 1)[0])
    lo, hi = np.percentile(boot, [2.5, 97.5])
    rho, p = spearmanr(x, y)
    return {"field": field, "slope": slope, "slope_lo": float(lo), "slope_hi": float(hi), "spearman": float(rho),
            "p_value": float(p), "runs": len(x)}


def run_sweep(args, scenario=None) -> int:
    """The ``sweep`` command (``scenario`` unused: each point is loaded with its own overrides)."""
    from autonomy.coverage import finite_or_null
    from autonomy.scenario import load_scenario, resolve_scenario_path

    from daemon.outputs import check_output_dir

    sets = getattr(args, "sweep_set", None) or getattr(args, "set", None) or []
    spec = parse_sweep_sets(sets, args.runs)
    out = check_output_dir(args.out, "-o")
    name = args.scenario or "dtu-paper"
    path = resolve_scenario_path(name)
    base = load_scenario(path, overrides=dict(spec.overrides))  # fail fast on bad input
    for v in spec.values:
        # Every swept value as `simulate --set` checks it, here: in a worker a bad one broke the
        # pool (BrokenProcessPool) and lost the whole sweep.  ~3 ms each.
        load_scenario(path, overrides=dict(spec.overrides) | {spec.key: v})
    jobs = sweep_jobs(name, spec, args.runs, base.planner.seed)
    rows = run_jobs(jobs, args.jobs, f"sweep {spec.key}")
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "sweep.csv", rows)
    figs = write_figures(out, spec.key, rows)
    failed = [r for r in rows if r.get("error")]
    for r in failed:
        print(f"warning: {spec.key}={r['value']} run {r['run']}: {r['error']}", file=sys.stderr)
    for s in _by_value(rows, "coverage_fraction"):
        print(f"{spec.key}={s[0]:g}: coverage {100 * s[1]:.1f}% (min {100 * s[2]:.1f}%, max {100 * s[3]:.1f}%)")
    trends = [t for t in (trend(rows, f) for f in TREND_FIELDS if rows and f in rows[0]) if t is not None]
    for t in trends:
        sure = "rises" if t["slope_lo"] > 0 else "falls" if t["slope_hi"] < 0 else "no clear trend"
        print(f"trend of {t['field']} over {spec.key}: slope {t['slope']:+.3g} per unit "
              f"(95% {t['slope_lo']:+.3g} .. {t['slope_hi']:+.3g}), Spearman {t['spearman']:+.2f} "
              f"(p {t['p_value']:.3f}): {sure}")
    if trends:
        # Strict JSON: a trend over runs with no obstacle has inf / nan in it (null here).
        (out / "trend.json").write_text(json.dumps(finite_or_null(trends), indent=1, allow_nan=False))
    print(f"wrote {out / 'sweep.csv'} ({len(rows)} runs, {len(failed)} failed), " + ", ".join(p.name for p in figs))
    return 0
