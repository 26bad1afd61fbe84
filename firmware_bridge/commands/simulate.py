"""``polyslam simulate``: run the filter in a simulated world and score it like the paper."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from firmware_bridge.cli_args import (
    UsageError,
    add_json_option,
    add_progress_option,
    add_rerun_option,
    format_count,
    make_output_dir,
    non_negative_int,
    output_dir,
    positive_int,
    progress_enabled,
    report_stream,
    write_json,
)

if TYPE_CHECKING:  # the heavy imports wait for `simulate` to run (fast `polyslam` start)
    from firmware_bridge.live_view import SimulationLog
    from firmware_bridge.simulation import RobotRun
    from firmware_bridge.team_simulation import TeamRun
    from mock_hw.world import World
    from slam_core.config import SlamConfig

#: Table 1 of the seed paper (100 Monte Carlo runs; mu_j was lost in the text).
PAPER_TABLE1 = {"r1": {"map_error_m": 0.17, "step_s": 0.61},
                "r2": {"map_error_m": 0.19, "step_s": 0.66},
                "r3": {"map_error_m": 0.34, "step_s": 0.62}}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="run the SLAM in a simulated world (default: the paper arena)",
        description="Run each robot's polynomial EKF SLAM in a simulated world and report "
                    "the paper's figures: time-averaged pose NEES (mu), map error (nu), "
                    "ATE RMSE, per-step compute time and landmark count.  By default the "
                    "robots run as a team: when two detect each other they exchange "
                    "polynomials (bytes counted) and merge; the same seeds are also run "
                    "with every robot alone for comparison.  --single-robot runs only "
                    "the robots alone.",
    )
    p.add_argument("--single-robot", action="store_true",
                   help="each robot maps alone (no rendezvous exchange)")
    p.add_argument("--robot", action="append", metavar="ID",
                   help="only this robot (repeatable; default: every robot of the world)")
    p.add_argument("--world", metavar="FILE", help="world TOML file or packaged name "
                   "(default: the paper arena); format in docs/world-format.md")
    p.add_argument("--config", metavar="FILE", help="TOML file whose [slam] table overrides "
                   "filter parameters (see slam_core/config.py)")
    p.add_argument("--runs", type=positive_int, default=1, metavar="N",
                   help="Monte Carlo runs, seeds S..S+N-1, over every core (default 1)")
    p.add_argument("--seed", type=non_negative_int, default=0, metavar="S",
                   help="first seed (default 0)")
    p.add_argument("--workers", type=positive_int, default=None, metavar="W",
                   help="worker processes (default: every core)")
    p.add_argument("--out", metavar="DIR", type=output_dir,
                   help="write a PNG and a map export (JSON) per robot of the first run; in "
                        "team mode also each robot alone and team.png (every map side by side)")
    add_json_option(p)
    add_progress_option(p)
    add_rerun_option(p)
    p.set_defaults(handler=run)


SIMULATED_SENSORS = ("the simulated robots carry the Khepera III's five ultrasound sensors "
                     "at their mounts (slam_core/khepera3.py)")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from firmware_bridge.simulation import run_many
    from mock_hw.world import load_world
    from slam_core.config import SlamConfig, load_config

    world = load_world(args.world)
    config = (load_config(args.config, fixed={"sensor_poses": SIMULATED_SENSORS})
              if args.config else SlamConfig())
    args.robot = list(dict.fromkeys(args.robot)) if args.robot else None  # --robot r1 --robot r1
    robot_ids = args.robot or [r.robot_id for r in world.robots]
    if not robot_ids:
        raise UsageError(f"{world.source}: robots: the world has no [[robots]] table to simulate")
    for rid in robot_ids:
        world.robot(rid)  # unknown ids fail here, before any work
    seeds = range(args.seed, args.seed + args.runs)
    live = open_live_view(args, world)
    if not args.single_robot:
        from slam_core.team.wire import check_degree

        check_degree(config.degree, str(args.config))  # ConfigError -> exit status 2
        return run_team_mode(args, world, config, seeds, live)
    from firmware_bridge.simulation import run_single

    runs: dict[str, list[RobotRun]] = {rid: [] for rid in robot_ids}
    with tqdm(total=len(robot_ids) * args.runs, desc="simulate", unit="run",
              disable=not progress_enabled(args), file=sys.stderr) as bar:
        if live is not None:  # the first seed in this process, logged as it runs
            for rid in robot_ids:
                runs[rid].append(run_single(world, rid, seeds[0], config, on_step=live.agent_step))
                bar.update()
            seeds = seeds[1:]
        for result in run_many(world, robot_ids, seeds, config, workers=args.workers) \
                if seeds else ():
            runs[result.robot_id].append(result)
            bar.update()
    summary = summarize(runs, args.runs, args.seed)
    print(format_table(summary, world, "each robot alone"), file=report_stream(args.json))
    finish(args, world, summary, runs, live=live)
    return 0


def open_live_view(args: argparse.Namespace, world: World) -> SimulationLog | None:
    """``--rerun``: the view the first seed is logged to while it runs (None without)."""
    if not args.rerun:
        return None
    from firmware_bridge.live_view import LiveView, SimulationLog

    return SimulationLog(LiveView(args.rerun, recording=f"simulate {world.name}"), world)


def finish(args: argparse.Namespace, world: World, summary: dict,
           runs: dict[str, list[RobotRun]], team: TeamRun | None = None,
           live: SimulationLog | None = None) -> None:
    if live is not None:
        live.view.close()
        if args.rerun.endswith(".rrd"):
            print(f"wrote {args.rerun} (seed {args.seed}; view it: rerun {args.rerun})",
                  file=report_stream(args.json))
    if args.out:
        write_outputs(args.out, world, {rid: min(rs, key=lambda r: r.seed)
                                        for rid, rs in runs.items()}, team=team)
        print(f"wrote plots and map exports to {args.out}/", file=report_stream(args.json))
    if args.json:
        write_json(args.json, summary)


def run_team_mode(args: argparse.Namespace, world: World, config: SlamConfig,
                  seeds: range, live: SimulationLog | None = None) -> int:
    from tqdm import tqdm

    from firmware_bridge.team_simulation import run_team_job, run_team_jobs

    robot_ids = args.robot or [r.robot_id for r in world.robots]
    jobs = []
    with tqdm(total=len(seeds), desc="simulate (team)", unit="run",
              disable=not progress_enabled(args), file=sys.stderr) as bar:
        if live is not None:  # the first seed in this process, logged as it runs
            jobs.append(run_team_job((world, seeds[0], config), on_step=live.team_step))
            bar.update()
            seeds = seeds[1:]
        for job in run_team_jobs(world, seeds, config, workers=args.workers) if seeds else ():
            jobs.append(job)
            bar.update()
    team_runs = {rid: [j.team.runs[rid] for j in jobs] for rid in robot_ids}
    single_runs = {rid: [j.single[rid] for j in jobs] for rid in robot_ids}
    summary = summarize(team_runs, args.runs, args.seed)  # seeds lost the live one
    alone = summarize(single_runs, args.runs, args.seed)
    for rid in robot_ids:
        rob = summary["robots"][rid]
        counters = [j.team.counters[rid] for j in jobs]
        rob["bytes_sent"] = float(np.mean([c.bytes_sent for c in counters]))
        rob["bytes_received"] = float(np.mean([c.bytes_received for c in counters]))
        rob["rendezvous"] = float(np.mean([c.rendezvous for c in counters]))
        rob["single_robot"] = {k: alone["robots"][rid][k] for k in
                               ("nees_mean", "map_error_m", "ate_rmse_m", "landmarks", "coverage",
                                "phantom_share", "phantom_far_share")}
        common = [j.common_error[rid] for j in jobs if rid in j.common_error]
        if common:
            rob["common_part"] = {
                "peer": common[0]["peer"],
                "map_error_m_team": _nanmean([c["team"] for c in common]),
                "map_error_m_single": _nanmean([c["single"] for c in common]),
                "runs_better_with_team": int(sum(c["team"] < c["single"] for c in common)),
                "runs_at_least_as_good_with_team": int(sum(c["team"] <= c["single"]
                                                           for c in common)),
                # the part the robot mapped alone (its own evidence) and the rest
                "own_part_map_error_m_team": _nanmean([c["own_team"] for c in common]),
                "own_part_map_error_m_single": _nanmean([c["own_single"] for c in common]),
                "own_part_runs_at_least_as_good_with_team": int(sum(
                    c["own_team"] <= c["own_single"] for c in common)),
                "rest_map_error_m_team": _nanmean([c["rest_team"] for c in common]),
                "rest_share_team": _nanmean([c["rest_share"] for c in common]),
                "coverage_team": _nanmean([c["coverage_team"] for c in common]),
                "coverage_single": _nanmean([c["coverage_single"] for c in common]),
                "runs": len(common),
            }
    exchanges = [ex for j in jobs for ex in j.team.exchanges]
    if exchanges:
        summary["exchange"] = {
            "count": len(exchanges),
            "entries_mean": float(np.mean([e.entries for e in exchanges])),
            "polynomial_bytes_mean": float(np.mean([e.delta_bytes for e in exchanges])),
            "polynomial_bytes_max": int(max(e.delta_bytes for e in exchanges)),
            "raw_points_bytes_mean": float(np.mean([e.raw_points_bytes for e in exchanges])),
            "grid_bytes_mean": float(np.mean([e.grid_bytes for e in exchanges])),
            "grid_probability_bytes_mean": float(np.mean([e.grid_probability_bytes
                                                          for e in exchanges])),
        }
    print(format_table(summary, world, "team exchange on"), file=report_stream(args.json))
    print(format_team(summary), file=report_stream(args.json))
    finish(args, world, summary, team_runs, team=jobs[0].team, live=live)
    if args.out:  # the same robots alone, for the paper's Fig. 7 versus Fig. 8
        write_outputs(args.out, world, {rid: min(rs, key=lambda r: r.seed)
                                        for rid, rs in single_runs.items()},
                      suffix="_alone", title="alone")
    return 0


def summarize(runs: dict[str, list[RobotRun]], n_runs: int, seed: int) -> dict:
    """Figures averaged over runs, per robot (keys as in the issue's JSON shape)."""
    from slam_core import metrics

    robots = {}
    for rid, rs in runs.items():
        per = [r.summary() for r in rs]
        steps = np.concatenate([r.step_s for r in rs])
        nees_all = np.stack([r.nees for r in rs])  # (runs, K+1)
        robots[rid] = {
            "nees_mean": float(np.mean([p["nees_mean"] for p in per])),
            "map_error_m": float(np.mean([p["map_error_m"] for p in per])),
            "map_error_m_p95": float(np.percentile([p["map_error_m"] for p in per], 95)),
            "ate_rmse_m": float(np.mean([p["ate_rmse_m"] for p in per])),
            "dead_reckoning_ate_rmse_m": float(np.mean([p["dead_reckoning_ate_rmse_m"]
                                                        for p in per])),
            "dead_reckoning_nees_mean": float(np.mean([p["dead_reckoning_nees_mean"]
                                                       for p in per])),
            "runs_ate_below_dead_reckoning": int(sum(p["ate_rmse_m"] < p["dead_reckoning_ate_rmse_m"]
                                                     for p in per)),
            "step_ms_median": float(np.median(steps) * 1e3),
            "step_ms_p99": float(np.percentile(steps, 99) * 1e3),
            "landmarks": float(np.mean([p["landmarks"] for p in per])),
            "coverage": float(np.mean([p["coverage"] for p in per])),
            "phantom_share": _nanmean([p["phantom_share"] for p in per]),
            "phantom_far_share": _nanmean([p["phantom_far_share"] for p in per]),
            "final_error_m": float(np.mean([p["final_error_m"] for p in per])),
            "final_error_m_max": float(np.max([p["final_error_m"] for p in per])),
            "dead_reckoning_final_error_m": float(np.mean([p["dead_reckoning_final_error_m"]
                                                           for p in per])),
            "duplicated_wall_m": float(np.mean([p["duplicated_wall_m"] for p in per])),
            "runs_with_duplicated_wall": int(sum(p["duplicated_walls"] > 0 for p in per)),
            "diverged_runs": int(sum(p["diverged_steps"] > 0 for p in per)),
            "nees_band_95": list(metrics.nees_band(3, nees_all.shape[0])),
            "anees_in_band_fraction": _anees_in_band(nees_all),
            "true_start_pose": dict(zip(("x_m", "y_m", "heading_deg"),
                                        _pose_deg(per[0]["true_start_pose"]), strict=True)),
        }
    return {"runs": n_runs, "seed": seed, "robots": robots}


def _nanmean(values: list[float]) -> float:
    """Mean of the values that are not NaN; NaN, without numpy's warning, when none is
    (a robot that mapped nothing, a shared boundary one robot never mapped)."""
    known = [v for v in values if not np.isnan(v)]
    return float(np.mean(known)) if known else float("nan")


def _pose_deg(pose: list[float]) -> list[float]:
    """[x_m, y_m, heading_rad] -> [x_m, y_m, heading_deg] (world files are in degrees)."""
    return [pose[0], pose[1], float(np.degrees(pose[2]))]


def _anees_in_band(nees: np.ndarray) -> float:
    """Fraction of steps k >= 1 whose average NEES over runs is in the 95 % band."""
    from slam_core import metrics

    lo, hi = metrics.nees_band(3, nees.shape[0])
    anees = nees[:, 1:].mean(axis=0)
    return float(np.mean((anees >= lo) & (anees <= hi)))


def format_table(summary: dict, world: World, mode: str) -> str:
    n = summary["runs"]
    paper_world = world.name in ("paper", "paper-ideal")  # Table 1: the paper arena only
    lo, hi = next(iter(summary["robots"].values()))["nees_band_95"]
    head = (f"{'robot':6} {'mu (NEES)':>11} {'nu [m]':>8} "
            + (f"{'paper nu':>9} " if paper_world else "")
            + f"{'ATE [m]':>8} {'DR ATE [m]':>10} {'DR mu':>7} {'step ms med/p99':>16} "
            + (f"{'paper tau':>10} " if paper_world else "") + f"{'landmarks':>9}")
    lines = [f"world {world.name!r}, {n} run(s) from seed {summary['seed']}, {mode}", head]
    outside = False
    for rid, r in summary["robots"].items():
        mark = " " if lo <= r["nees_mean"] <= hi else "*"
        outside |= mark == "*"
        row = f"{rid:6} {r['nees_mean']:10.2f}{mark} {r['map_error_m']:8.3f} "
        if paper_world:
            paper = PAPER_TABLE1.get(rid, {})
            row += f"{paper['map_error_m']:9.2f} " if paper else f"{'-':>9} "
        row += (f"{r['ate_rmse_m']:8.3f} {r['dead_reckoning_ate_rmse_m']:10.3f} "
                f"{r['dead_reckoning_nees_mean']:7.2f} "
                f"{r['step_ms_median']:7.2f}/{r['step_ms_p99']:<8.2f} ")
        if paper_world:
            paper = PAPER_TABLE1.get(rid, {})
            row += f"{paper['step_s'] * 1e3:7.0f} ms " if paper else f"{'-':>10} "
        lines.append(row + f"{r['landmarks']:9.1f}")
    lines.append(f"mu: time-averaged NEES, 3 dof (ideal 3; 95 % chi2 band of a {n}-run average: "
                 f"[{lo:.2f}, {hi:.2f}]" + ("; * outside it" if outside else "") + ")."
                 + ("  Paper: Table 1; tau is Matlab R2012 on an i7 Q720." if paper_world else "")
                 + "\nDR: dead reckoning, the same seeds with no range reading; SLAM ATE below "
                 "it in " + ", ".join(f"{rid} {r['runs_ate_below_dead_reckoning']}/{n}"
                                      for rid, r in summary["robots"].items()) + " runs.")
    lines.append("final position error [m] mean/max (DR mean); wall mapped twice [m] "
                 "(runs with one): " + ", ".join(
                     f"{rid} {r['final_error_m']:.3f}/{r['final_error_m_max']:.3f} "
                     f"({r['dead_reckoning_final_error_m']:.3f}); {r['duplicated_wall_m']:.2f} "
                     f"({r['runs_with_duplicated_wall']}/{n})"
                     for rid, r in summary["robots"].items()) + ".")
    return "\n".join(lines)


def format_team(summary: dict) -> str:
    lines = [f"{'robot':6} {'rendezvous':>10} {'sent [B]':>9} {'received [B]':>12} "
             f"{'nu alone/team [m]':>18} {'coverage alone/team':>20}"]
    for rid, r in summary["robots"].items():
        alone = r["single_robot"]
        lines.append(f"{rid:6} {format_count(r['rendezvous']):>10} {r['bytes_sent']:9.0f} "
                     f"{r['bytes_received']:12.0f} {alone['map_error_m']:9.3f}/{r['map_error_m']:<8.3f}"
                     f" {alone['coverage'] * 100:11.0f}%/{r['coverage'] * 100:.0f}%")
    ex = summary.get("exchange")
    if ex:
        lines.append(
            f"per map exchange ({ex['count']} in all): {ex['entries_mean']:.1f} polynomials, "
            f"{ex['polynomial_bytes_mean']:.0f} B (max {ex['polynomial_bytes_max']} B); raw range "
            f"points since the last rendezvous {ex['raw_points_bytes_mean']:.0f} B "
            f"(x{ex['raw_points_bytes_mean'] / ex['polynomial_bytes_mean']:.1f}); zlib'ed 5 cm "
            f"occupancy grid of the sender's mapped area: ternary {ex['grid_bytes_mean']:.0f} B "
            f"(x{ex['grid_bytes_mean'] / ex['polynomial_bytes_mean']:.1f}), int8 probability "
            f"{ex['grid_probability_bytes_mean']:.0f} B "
            f"(x{ex['grid_probability_bytes_mean'] / ex['polynomial_bytes_mean']:.1f})")
    for rid, r in summary["robots"].items():
        c = r.get("common_part")
        if c:
            lines.append(
                f"{rid}: on the boundary {rid} and {c['peer']} both saw: map error alone "
                f"{c['map_error_m_single']:.3f} m, with the exchange {c['map_error_m_team']:.3f} m "
                f"(lower in {c['runs_better_with_team']}/{c['runs']} runs, at most alone's in "
                f"{c['runs_at_least_as_good_with_team']}); coverage alone "
                f"{c['coverage_single'] * 100:.0f}%, with the exchange {c['coverage_team'] * 100:.0f}%"
                f" (paper Figs. 7-8); where {rid} alone mapped it: "
                f"{c['own_part_map_error_m_single']:.3f} -> {c['own_part_map_error_m_team']:.3f} m "
                f"(at most alone's in {c['own_part_runs_at_least_as_good_with_team']}/"
                f"{c['runs']}), the rest {c['rest_map_error_m_team']:.3f} m "
                f"({c['rest_share_team'] * 100:.0f}% of the team map's points there)")
    return "\n".join(lines)


def write_outputs(out: Path, world: World, runs: dict[str, RobotRun], suffix: str = "",
                  title: str = "", team: TeamRun | None = None) -> None:
    """A PNG per robot (``<robot><suffix>.png``) and, without a suffix, its map export; with
    ``team`` (the first seed's team run) the plots mark received polynomials, teammates and
    rendezvous, and ``team.png`` shows every robot's map side by side."""
    from firmware_bridge.map_export import map_export
    from firmware_bridge.plots import plot_run, plot_team

    make_output_dir(out)
    for rid, run in runs.items():
        plot_run(run, world, out / f"{rid}{suffix}.png", title=title, team=team)
        if suffix:
            continue
        export = map_export(rid, run.map, run.seed)
        (out / f"{rid}_map.json").write_text(json.dumps(export, indent=2) + "\n")
    if team is not None and len(team.runs) > 1:
        plot_team(team, world, out / "team.png")
