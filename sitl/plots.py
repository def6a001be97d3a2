"""Figures for `plan`, `simulate` and `sweep` (matplotlib, Agg backend, written to PNG)."""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402

from autonomy.milestones import voronoi_polygons  # noqa: E402
from autonomy.scenario import Cylinder, Scenario  # noqa: E402


def _scale_bar(ax, length_m: float | None = None):
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    span = x1 - x0
    if length_m is None:
        raw = span / 5.0
        mag = 10 ** math.floor(math.log10(raw))
        length_m = max(m for m in (1, 2, 5, 10) if m * mag <= raw) * mag
    bx = x0 + 0.05 * span
    by = y0 + 0.05 * (y1 - y0)
    ax.plot([bx, bx + length_m], [by, by], color="k", lw=3)
    ax.text(bx + length_m / 2, by + 0.015 * (y1 - y0), f"{length_m:g} m", ha="center", va="bottom", fontsize=8)


def _north_arrow(ax):
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    x = x1 - 0.06 * (x1 - x0)
    y = y1 - 0.12 * (y1 - y0)
    ax.annotate("N", xy=(x, y + 0.08 * (y1 - y0)), xytext=(x, y), ha="center", fontsize=10, fontweight="bold",
                arrowprops=dict(arrowstyle="-|>", color="k"))


def draw_scenario(ax, scenario: Scenario, *, show_unknown: bool = True):
    poly = scenario.fence.polygon_enu_m
    ax.add_patch(Polygon(poly, closed=True, fill=False, ec="red", lw=2, label="geofence"))
    c = scenario.planner.safety_clearance_m
    for o in scenario.obstacles:
        if not isinstance(o, Cylinder):
            continue
        if not o.known and not show_unknown:
            continue
        style = dict(fc="dimgray", ec="k", alpha=0.85) if o.known else dict(fc="none", ec="purple", hatch="//", lw=1.5)
        ax.add_patch(Circle(tuple(o.center_enu_m), o.radius_m, **style))
        ax.add_patch(Circle(tuple(o.center_enu_m), o.radius_m + c, fill=False, ec="k", ls=":", lw=0.8))
        label = f"{o.height_m:g} m" + ("" if o.known else f"\nunknown, t={o.appears_at_s:g}s")
        ax.text(o.center_enu_m[0], o.center_enu_m[1], label, ha="center", va="center", fontsize=6,
                color="w" if o.known else "purple")


def _frame_axes(ax, scenario: Scenario, margin_m: float = 40.0):
    poly = scenario.fence.polygon_enu_m
    lo, hi = poly.min(axis=0) - margin_m, poly.max(axis=0) + margin_m
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    _scale_bar(ax)
    _north_arrow(ax)


def plot_plan(path, scenario: Scenario, plan) -> None:
    """Fence, obstacles with clearance rings, a risk slice, samples, milestones + Voronoi cells, tour."""
    fig, ax = plt.subplots(figsize=(8, 9), dpi=110)
    grid = plan.grid
    iz = int(np.clip(np.floor((scenario.camera.survey_alt_m - (grid.origin_m[2] - grid.resolution_m / 2)) / grid.resolution_m),
                     0, grid.shape[2] - 1))
    r = grid.resolution_m
    extent = [grid.origin_m[0] - r / 2, grid.origin_m[0] + (grid.shape[0] - 0.5) * r,
              grid.origin_m[1] - r / 2, grid.origin_m[1] + (grid.shape[1] - 0.5) * r]
    im = ax.imshow(grid.risk[:, :, iz].T, origin="lower", extent=extent, cmap="YlOrRd", vmin=0, vmax=1, alpha=0.55)
    fig.colorbar(im, ax=ax, shrink=0.6, label=f"C_risk at z = {grid.origin_m[2] + iz * r:.0f} m (cell {r:.0f} m)")
    draw_scenario(ax, scenario)
    s = plan.samples.points_m
    ax.scatter(s[:, 0], s[:, 1], s=3, c="tab:blue", alpha=0.35, label=f"safe samples ({len(s)})")
    poly = scenario.fence.polygon_enu_m
    bbox = (poly[:, 0].min(), poly[:, 1].min(), poly[:, 0].max(), poly[:, 1].max())
    for cell in voronoi_polygons(plan.all_milestones_m[:, :2], bbox):
        ax.add_patch(Polygon(cell, closed=True, fill=False, ec="tab:green", lw=0.8, ls="--"))
    w = plan.waypoints_m
    ax.plot(w[:, 0], w[:, 1], "-", color="gold", lw=2.2, label=f"tour ({plan.length_m:.0f} m)")
    ax.plot(w[:, 0], w[:, 1], ".", color="darkgoldenrod", ms=5)
    m = plan.milestones_m
    ax.scatter(m[:, 0], m[:, 1], s=70, marker="*", c="tab:green", ec="k", zorder=5, label=f"milestones ({len(m)})")
    for k, p in enumerate(m):
        ax.text(p[0] + 6, p[1] + 6, str(k + 1), fontsize=8, color="darkgreen", fontweight="bold")
    ax.scatter([w[0, 0]], [w[0, 1]], s=80, marker="^", c="tab:red", ec="k", zorder=6, label="entry")
    _frame_axes(ax, scenario)
    ax.set_title(f"{scenario.name}: global plan")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.85)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_flight(path, scenario: Scenario, result) -> None:
    """Planned vs flown path, obstacles (the pop-up ones hatched), aircraft tracks, dodge points, coverage."""
    fig, ax = plt.subplots(figsize=(8, 9), dpi=110)
    seen = result.coverage_seen
    r = result.coverage_resolution_m
    o = result.coverage_origin_m
    extent = [o[0] - r / 2, o[0] + (seen.shape[0] - 0.5) * r, o[1] - r / 2, o[1] + (seen.shape[1] - 0.5) * r]
    ax.imshow(np.where(seen, 1.0, np.nan).T, origin="lower", extent=extent, cmap="Greens", vmin=0, vmax=2.5, alpha=0.6)
    draw_scenario(ax, scenario)
    w = result.plan.waypoints_m
    ax.plot(w[:, 0], w[:, 1], "--", color="gold", lw=1.8, label=f"planned ({result.plan.length_m:.0f} m)")
    t = result.track_m
    ax.plot(t[:, 0], t[:, 1], "-", color="tab:blue", lw=1.4, label=f"flown ({result.report['path_length_m']:.0f} m)")
    for k, (ident, tr) in enumerate(result.sphere_tracks.items()):
        ax.plot(tr[:, 1], tr[:, 2], "-", color="tab:red", lw=1.0, alpha=0.8, label="aircraft" if k == 0 else None)
        ax.plot(tr[-1, 1], tr[-1, 2], "o", color="tab:red", ms=4)
    if len(result.dodge_points_m):
        d = result.dodge_points_m
        ax.scatter(d[:, 0], d[:, 1], marker="x", c="magenta", s=35, zorder=6, label=f"dodge points ({len(d)})")
    m = result.plan.milestones_m
    ax.scatter(m[:, 0], m[:, 1], s=60, marker="*", c="tab:green", ec="k", zorder=5, label="milestones")
    imin = int(np.argmin(result.separation_m))
    ax.scatter([t[imin, 0]], [t[imin, 1]], s=90, facecolors="none", edgecolors="k", lw=1.5, zorder=7,
               label=f"min separation {result.separation_m[imin]:.1f} m")
    _frame_axes(ax, scenario)
    rep = result.report
    ax.set_title(f"{scenario.name}: coverage {rep['coverage_fraction'] * 100:.1f}%, min sep {rep['min_separation_m']:.1f} m, "
                 f"replans {rep['replans']}", fontsize=9)
    ax.legend(loc="upper left", fontsize=7, framealpha=0.85)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
