"""Race-car commands (paper §4.2): ``collect-tires``, ``race``, ``evaluate``, ``figures``.
Library modules are imported inside the commands (see :mod:`.common`)."""

from __future__ import annotations

import sys
from pathlib import Path

from ..data import SHIPPED, data_path
from .common import (EXIT_NOT_COMPLETED, PathRoles, UsageError, UserError, check_output_dir, check_output_file,
                     check_plot, check_seed_range, int_range, load_model, load_track, seed_arg, single_thread,
                     workers_arg, write_json)
from .configuration import add_configuration, print_config, resolve
from .io import naming, print_wrote
from .errors import EnvironmentFailure
from .provenance import provenance

#: ``race``'s everyday flags, each a thin alias of one dotted setting of
#: :class:`~metampc_drake.experiments.race_config.RaceConfig` (flag: (argument, setting))
RACE_ALIASES = {"--track": ("track", "track"), "--tire": ("tire", "tire"), "--laps": ("laps", "laps"),
                "--seed": ("seed", "seed"), "--solver": ("solver", "mpcc.solver"),
                "--grip-change": ("grip_change", "grip_change")}
#: ``evaluate``'s, of :class:`~metampc_drake.experiments.evaluation_config.EvaluationConfig`
EVALUATE_ALIASES = {"--realizations": ("realizations", "realizations"), "--seed": ("seed", "seed"),
                    "--methods": ("methods", "methods"), "--solver": ("solver", "mpcc.solver")}


def race_config(args):
    """The :class:`~metampc_drake.experiments.race_config.RaceConfig` of ``race`` arguments
    (:func:`~.configuration.resolve`)."""
    from ..experiments.race_config import RaceConfig
    return resolve(RaceConfig, args, RACE_ALIASES)


def evaluation_settings(args):
    """The :class:`~metampc_drake.experiments.evaluation_config.EvaluationConfig` of ``evaluate``
    arguments."""
    from ..experiments.evaluation_config import EvaluationConfig
    return resolve(EvaluationConfig, args, EVALUATE_ALIASES, paths=("track", "checkpoints"))


def check_track(config, track):
    """The band must leave room on the track (exit 2 otherwise)."""
    try:
        config.check_track(track)
    except ValueError as e:
        raise UsageError(str(e)) from None


def cmd_collect_tires(args):
    single_thread()  # numpy/torch are not loaded yet at this point
    check_seed_range(args.seed, 7, "tire tasks")
    check_output_file(args.out, "--out")
    check_output_file(args.json, "--json")
    PathRoles().output("--out", args.out).output("--json", args.json).check()
    from ..experiments import tires
    data = tires.collect_tire_data(seed0=args.seed, points_per_task=args.points, solver=args.solver,
                                   progress=not args.quiet, controller=args.controller)
    tires.save_tire_data(data, args.out)
    summary = {"tasks": [{"tires": t["tires"].tolist(), "seed": t["seed"], "points": int(len(t["s"])),
                          "steps": int(len(t["t"])), "valid_steps": t["valid"], "progress_m": t["lap_progress_m"]}
                         for t in data["tasks"]], "info": data["info"], "out": str(args.out)}
    wrote = write_json(args.json, summary)
    print(f"collected {len(data['tasks'])} tire tasks x {args.points} points -> {args.out}")
    print_wrote(wrote)


def race_meshcat(args):
    """A recording Meshcat for ``--meshcat`` / ``--meshcat-html``, else None.

    Drake's Meshcat records only inside a running instance, and every instance serves a websocket:
    for ``--meshcat-html`` alone it listens on localhost only, silently (no URL is printed: nobody
    is meant to connect), and closes with the command."""
    if not (args.meshcat or args.meshcat_html):
        return None
    import logging

    from pydrake.geometry import Meshcat, MeshcatParams

    from ..systems.race_visualizer import start_recording
    drake_log = logging.getLogger("drake")
    level = drake_log.level
    try:
        if args.meshcat:
            meshcat = Meshcat()
        else:
            drake_log.setLevel(logging.WARNING)  # Drake announces the URL at INFO
            meshcat = Meshcat(MeshcatParams(host="localhost"))
    except RuntimeError as e:
        raise EnvironmentFailure(f"cannot start Meshcat: {e}") from None
    finally:
        drake_log.setLevel(level)
    if args.meshcat:
        print(f"Meshcat: watch the race at {meshcat.web_url()}", flush=True)
    start_recording(meshcat)
    return meshcat


def finish_meshcat(meshcat, args):
    """Publish the replay and write ``--meshcat-html`` (atomically); returns the file written or None."""
    from ..systems.race_visualizer import publish_recording, save_html
    if args.meshcat_html:
        return save_html(meshcat, args.meshcat_html)
    publish_recording(meshcat)
    return None


def track_input(config):
    """The track file a race reads (the shipped paper track by default)."""
    return config.track if config.track is not None else data_path("paper_track.json")


def cmd_race(args):
    """Race; writes only the outputs asked for (``--json``, ``--plot``, ``--meshcat-html``), then
    prints its summary.  Exit 3 when the car did not complete its laps.  ``--print-config``: the
    resolved configuration, nothing raced."""
    config = race_config(args)
    if args.print_config:
        from ..experiments.evaluation_config import RACE_HEADER
        print_config(config, RACE_HEADER)
        return None
    from ..experiments import race as exp
    if args.checkpoint and args.controller not in exp.LEARNED:
        raise UsageError(f"--checkpoint is for the learning controllers ({', '.join(exp.LEARNED)})")
    check_output_file(args.json, "--json")
    check_plot(args.plot)
    check_output_file(args.meshcat_html, "--meshcat-html")
    learned = args.controller in exp.LEARNED
    ckpt = (args.checkpoint or data_path(SHIPPED["race-car"][args.controller])) if learned else None
    (PathRoles().input("--config", args.config).input("--track", track_input(config)).input("--checkpoint", ckpt)
     .output("--json", args.json).output("--plot", args.plot).output("--meshcat-html", args.meshcat_html).check())
    track = load_track(config.track)
    check_track(config, track)
    model = record = None
    if learned:
        model, record = load_model(ckpt, system="race-car", method=args.controller, output_dim=2)
    meshcat = race_meshcat(args)
    result, run = exp.race(args.controller, config, model=model, track=track, meshcat=meshcat, announce=announce)
    result["checkpoint"] = record  # path, method, system and SHA-256 of a learning controller's checkpoint
    result["config"] = config.to_dict()  # the resolved configuration: RaceConfig with its MpccSettings
    result["provenance"] = provenance()  # the package's version, the checkout's commit, the libraries
    wrote = [write_json(args.json, result)]
    if args.plot:
        from ..analysis.plotting import plot_grip_change, plot_race
        with naming("--plot", args.plot):
            (plot_grip_change if config.grip_change is not None else plot_race)(track, run, result, args.plot)
        wrote.append(args.plot)
    if meshcat is not None:
        with naming("--meshcat-html", args.meshcat_html):
            wrote.append(finish_meshcat(meshcat, args))
    print_race(result, track, config.laps)
    print_wrote(*wrote)
    if args.meshcat and sys.stdin.isatty():
        input(f"Meshcat replay at {meshcat.web_url()}; press Enter to quit ")
    problem = not_as_asked(result, config.laps)
    if problem is not None:
        print(f"metampc race: {problem} (exit {EXIT_NOT_COMPLETED})", file=sys.stderr)
        return EXIT_NOT_COMPLETED
    return None


def announce(message: str):
    """A library's notice before a long step (numba compiling its kernels), on stderr at once."""
    print(f"metampc race: {message}", file=sys.stderr, flush=True)


def not_as_asked(result, laps) -> str | None:
    """Why a finished race is not what was asked (exit 3), or None: it did not complete its laps,
    or it completed them outside the band the MPCC enforces (its verdict's ``within_band``)."""
    if not result["completed"]:
        return f"the race did not complete: {result['laps_completed']}/{laps} laps"
    v = result["verdict"]
    if not v["within_band"]:
        return (f"the race completed {v['laps_completed']}/{laps} laps but left the band the MPCC enforces by "
                f"{v['band_excursion_mm']:.1f} mm (more than the {v['band_tolerance_mm']:g} mm tolerance)")
    return None


def mpcc_configuration(result) -> str:
    """One line of a race result's MPCC configuration."""
    parts = [result["solver"], f"N = {result['horizon']}"]
    if result["solver"] == "rti":
        parts.append(f"QP × {result['rti_iterations']}"
                     + (f" (+{result['rti_extra_iterations']} while the dynamics break)" if result.get("rti_extra_iterations") else "")
                     + f" ({result.get('qp_solver', 'clarabel')})")
        parts.append(f"{result.get('model_backend', 'numpy')} model")
        if result.get("band_tightening_m"):
            parts.append(f"band tightened by {result['band_tightening_m']:g} m")
    elif result.get("model_backend", "numpy") != "numpy":
        parts.append(f"{result['model_backend']} model")
    parts.append("no slip bound" if result["slip_max_rad"] is None else f"slip ≤ {result['slip_max_rad']:g} rad")
    parts.append(f"band ±{result['margin_m']:.3g} m from the edges" if result.get("band_m") is None
                 else f"band ±{result['band_m']:g} m")
    parts.append(f"v ≤ {result['v_max']:g} m/s")
    if result.get("cautious"):
        parts.append(f"cautious κ = {result['cautious']:g}")
    return ", ".join(parts)


def band_text(result) -> str:
    """The band a race's MPCC enforces, in words: the track's edges pulled in by ``margin_m``."""
    inside = f"{result['margin_m']:.3f} m inside each edge"
    return inside if result.get("band_m") is None else f"{inside}: ±{result['band_m']:g} m where the track is narrowest"


def _mm(metres) -> str:
    return f"{1e3 * metres:.1f} mm"


def print_race(result, track, laps):
    """The race's summary on stdout: what was raced, each figure with its unit and meaning, and
    one verdict line last (:func:`~metampc_drake.analysis.metrics.verdict`)."""
    v = result["verdict"]
    times = ", ".join(f"{t:.2f} s" for t in result["lap_times"]) or "none"
    print(f"{result['controller']} on {track.name} ({track.length:.2f} m a lap), seed {result['seed']}: "
          f"{'completed' if result['completed'] else 'did NOT complete'} {result['laps_completed']}/{laps} laps "
          f"[{times}]{' (crashed)' if result.get('crashed') else ''}; lap 1 from a standing start")
    if result["rmse_vs_ground_truth"] is not None:
        print(f"headline: path RMSE against the ground truth's path {_mm(result['rmse_vs_ground_truth'])} (lap 1, at "
              f"equal progress: how far apart the two paths are across the track); at equal time "
              f"{_mm(result['rmse_vs_ground_truth_time'])} (also charges being ahead or behind)")
        print(f"  the ground truth: the MPCC that knows the plant's tires, in the same configuration and noise "
              f"({mpcc_configuration(result)})")
    elif result["controller"] == "ground-truth":
        print("headline: none (the path RMSE of the other controllers is measured against this one's path)")
    else:
        print("headline: no path RMSE (it needs lap 1 completed by this controller and the ground truth)")
    print(f"band: the car's centre at most {v['band_excursion_mm']:.1f} mm beyond the band the MPCC enforces "
          f"({band_text(result)}), over the race's laps")
    print(f"speed: peak |v| = √(v_x² + v_y²) {result['peak_speed']:.2f} m/s; peak v_x {result['peak_v_x']:.2f} m/s, "
          f"which the MPCC bounds by v_x ≤ {result['v_max']:g} m/s in its plans (the measured state is not bounded)")
    ms, period = result["solve_ms"], 1e3 * result["control_period_s"]
    if ms is not None:
        print(f"solve time, {result['warm_solves']} warm steps: median {ms['median']:.1f} ms, p95 {ms['p95']:.1f} ms, "
              f"p99 {ms['p99']:.1f} ms, max {ms['max']:.1f} ms; {result['over_budget_steps']} over the {period:.1f} ms "
              f"control period ({100 * result['over_budget_share']:.1f} %)")
    if result.get("first_solve_ms") is not None:
        print(f"first solve {result['first_solve_ms']:.1f} ms: the cold start at the initialization, before the car "
              f"moves (no plan to start from; not in the statistics above)")
    print(f"solver failures: {result['solver_failures']} of {result['solves']} solves (each applied the previous "
          f"plan's next input)")
    pfe = result.get("planned_force_error")
    if pfe and pfe["plans"]:
        lo, hi = pfe["laps"]
        print(f"tire force error where the MPCC plans, lap{'s' if hi > lo else ''} {lo}{f'–{hi}' if hi > lo else ''} "
              f"(the learned model against the true tires at the planned slips): RMS {1e3 * pfe['rms_N']:.1f} mN, max "
              f"{1e3 * pfe['max_N']:.1f} mN over {pfe['plans']} plans (planned slips up to "
              f"{pfe['max_planned_slip_rad']:.2f} rad)")
    if result.get("change_test"):
        ct = result["change_test"]
        times = ", ".join(f"{t:.2f}" for t in ct["reset_times_s"]) or "none"
        print(f"tire BLR change test (window {ct['window']}, false alarm {ct['false_alarm']:g}): "
              f"{ct['resets']} resets, at t = {times} s")
    for ev in (result.get("grip") or {}).get("changes", []):
        rec = (f"not within the {ev['observed_s']:.2f} s observed" if ev["recovery_s"] is None
               else f"{ev['recovery_s']:.2f} s")
        pre = "n/a" if ev["pre_error_N"] is None else f"{ev['pre_error_N']:.4f} N"
        print(f"grip -> {ev['grip_to']:g} at t = {ev['t_s']:.2f} s: tire error before {pre}, back within 2x after {rec}")
    print(verdict_line(v))


def verdict_line(v) -> str:
    """``verdict: ...``: the laps, the band (within its tolerance) and the period at p99."""
    laps = f"{v['laps_completed']}/{v['laps']} laps completed" + ("" if v["completed"] else " (NOT all)")
    band = (f"within the band ({v['band_excursion_mm']:.1f} mm beyond it, tolerance {v['band_tolerance_mm']:g} mm)"
            if v["within_band"] else
            f"OUTSIDE the band ({v['band_excursion_mm']:.1f} mm beyond it, more than the {v['band_tolerance_mm']:g} mm "
            "tolerance)")
    if v["within_period_p99"] is None:
        period = "no warm solve timed"
    else:
        period = (f"{'within' if v['within_period_p99'] else 'OVER'} the {v['control_period_ms']:.1f} ms control "
                  f"period at p99 ({v['p99_ms']:.1f} ms{'' if v['within_period_p99'] else ': on this machine, now'})")
    return f"verdict: {laps}; {band}; {period}"


def cmd_evaluate(args):
    """Monte Carlo; exit 3 when races did not complete (not counted when ``time_limit`` stops them).
    ``--print-config``: the resolved configuration (what ``DIR/config.toml`` keeps), nothing raced."""
    settings = evaluation_settings(args)
    if args.print_config:
        from ..experiments.evaluation_config import HEADER
        print_config(settings, HEADER)
        return None
    if args.out is None:
        raise UsageError("the following arguments are required: --out (see metampc evaluate --help)")
    from ..experiments import evaluate as ev
    from ..experiments.race import LEARNED
    check_seed_range(settings.seed, settings.realizations, "realizations")
    check_output_file(args.json, "--json")
    check_output_dir(args.out, "--out", files=ev.OUTPUT_FILES, trees=(ev.RESULTS,))  # (config.json: an input too)
    roles = PathRoles().input("--config", args.config).input("track", track_input(settings))
    for name in (m for m in settings.methods if m in LEARNED):
        given = settings.checkpoints.get(name)
        roles.input(f"checkpoints.{name}" if given else f"the shipped checkpoint of {name}",
                    given or data_path(SHIPPED["race-car"][name]))
    own = [f for f in ev.DIRECTORY_FILES  # the directory's own config.toml may be the --config read again
           if not (f == ev.CONFIG_TOML and args.config is not None
                   and Path(args.config).resolve() == (Path(args.out) / f).resolve())]
    roles.output_dir("--out", args.out, files=own, trees=(ev.RESULTS,)).output("--json", args.json)
    roles.check()
    if args.scheduler is not None:  # reachable, before the directory is made (exit 2)
        try:
            ev.check_scheduler(args.scheduler)
        except ev.SchedulerError as e:
            raise UsageError(str(e)) from None
    # a clear error before any worker starts
    track = load_track(settings.track)
    check_track(settings, track)
    for name, path in settings.checkpoints.items():
        load_model(path, system="race-car", method=name, output_dim=2, option=f"checkpoints.{name}")
    try:
        config = ev.evaluation_config(settings.methods, settings.race_config(), settings.checkpoints)
        summary = ev.evaluate(config, settings.realizations, args.out, workers=args.workers,
                              scheduler=args.scheduler, progress=not args.quiet)
    except ev.EvaluationError as e:
        raise UserError(str(e)) from None
    wrote = write_json(args.json, summary)
    for name, entry in summary["methods"].items():
        if name == "ground-truth":
            lap = entry["lap_time_s"]["median"]
            print(f"{name:>12}: n {entry['n']}, lap 1 median " + ("none finished" if lap is None else f"{lap:.3f} s"))
            continue
        paper = entry["paper"]
        print(f"{name:>12}: n {entry['n_rmse']}/{entry['n']}, RMSE median {entry['median'] or float('nan'):.4f} m "
              f"IQR [{entry['q1'] or float('nan'):.4f}, {entry['q3'] or float('nan'):.4f}]"
              + (f" (paper {paper['median']:.4f})" if paper else "")
              + f", solver failures {entry['solver_failures']}")
    floor = summary["floors"]["ground_truth_other_noise"]
    if floor["median"] is not None:
        print(f"{'noise floor':>12}: the ground truth against itself under the next seed, median {floor['median']:.4f} m "
              f"IQR [{floor['q1']:.4f}, {floor['q3']:.4f}]")
    print(f"wall time {summary['wall_time_s']:.0f} s for {summary['computed']} realizations ({summary['engine']}, "
          f"{args.workers} workers); wrote {Path(args.out) / 'summary.json'}")
    print_wrote(wrote)
    incomplete = sum(entry["n_incomplete"] for entry in summary["methods"].values())
    if incomplete and settings.time_limit is None:
        print(f"metampc evaluate: {incomplete} race(s) did not complete lap 1 (exit {EXIT_NOT_COMPLETED})",
              file=sys.stderr)
        return EXIT_NOT_COMPLETED
    return None


def cmd_figures(args):
    single_thread()  # numpy/torch are not loaded yet at this point
    from ..analysis.figures import FIGURES, FigureConfig, FigureInputError, make_figures
    check_output_dir(args.out, "--out", files=(*FIGURES.values(), "figures.json"))
    check_output_file(args.json, "--json")
    only = None if args.only is None else [n.strip() for n in args.only.split(",")]
    unknown = [n for n in only or [] if n not in FIGURES]
    if unknown or only == []:
        raise UsageError(f"--only: unknown figure {', '.join(map(repr, unknown)) or '(none given)'}; "
                         f"choose from {', '.join(FIGURES)}")
    roles = PathRoles().output_dir("--out", args.out, files=(*FIGURES.values(), "figures.json"))
    if args.evaluate_dir is not None:
        roles.input("--evaluate-dir", Path(args.evaluate_dir) / "summary.json")
    roles.output("--json", args.json).check()
    overrides = {"seed": args.seed} if args.solver is None else {"seed": args.seed, "solver": args.solver}
    config = FigureConfig.quick(**overrides) if args.quick else FigureConfig(**overrides)
    try:
        manifest = make_figures(args.out, quick=args.quick, evaluate_dir=args.evaluate_dir, config=config,
                                only=only)
    except FigureInputError as e:
        raise UserError(str(e)) from None
    wrote = write_json(args.json, manifest)
    print(f"{len(manifest['figures'])} figures in {args.out} ({manifest['seconds']:.0f} s)"
          + "".join(f"; skipped {name}: {why}" for name, why in manifest["skipped"].items()))
    print_wrote(wrote)


# ----------------------------------------------------------------------------- parsers

def add_collect_tires(sub):
    p = sub.add_parser("collect-tires", help="collect race-car tire (slip, force) data: each task's ground-truth "
                                             "MPCC, 7 tasks, 1 lap")
    p.add_argument("--controller", choices=("ground-truth", "nominal"), default="ground-truth",
                   help="who races each task: its own ground-truth MPCC (default: racing slips) or the base "
                        "tire's MPCC (a model that is wrong on the other tasks: spins)")
    p.add_argument("--out", required=True, metavar="NPZ")
    p.add_argument("--seed", type=seed_arg, default=0, help="noise seed of the first task (task i uses seed+i)")
    p.add_argument("--points", type=int_range(1, 100_000), default=200, help="samples per task (default 200)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON here")
    p.add_argument("--solver", choices=("snopt", "ipopt", "rti"), default="rti",
                   help="MPCC solver (default rti, as for the shipped dataset)")
    p.set_defaults(func=cmd_collect_tires)


def add_race(sub):
    p = sub.add_parser("race", help="race the miniature car with an MPCC on a track (the main job: "
                                    "`metampc race` races an unseen tire with MMPC from the shipped checkpoint)",
                       description="Race the miniature car (paper §4.2). The configuration (RaceConfig and "
                                   "its MPCC's settings) comes from the settings' defaults < --config < the flags "
                                   "below < --set; --print-config shows it (docs/race_car.md).")
    p.add_argument("--controller", choices=("ground-truth", "nominal", "mmpc", "mmpc-gp", "alpaca"),
                   default="mmpc",
                   help="ground-truth: perfect tire knowledge; nominal: the base tire, no learning; "
                        "mmpc, mmpc-gp, alpaca: meta-trained tire features adapted online by BLR (default mmpc)")
    p.add_argument("--checkpoint", metavar="CKPT", help="tire checkpoint of a learning controller "
                                                        "(default: the shipped one of that method)")
    p.add_argument("--track", metavar="JSON", help="track in the ORCA format {X,Y,X_i,Y_i,X_o,Y_o} (the "
                                                   "setting track; default: the paper's track)")
    p.add_argument("--tire", metavar="B,C,D",
                   help="rear Pacejka tire of the plant, front: the same B, C and D·l_r/l_f (the setting tire; "
                        "default: the base tire with B, C, D × 1.2, none of the 7 meta-training tasks)")
    p.add_argument("--laps", metavar="N", help="laps to race, 1..20 (the setting laps)")
    p.add_argument("--seed", metavar="S", help="process noise seed in [0, 2**32) (the setting seed)")
    p.add_argument("--solver", metavar="{rti,snopt,ipopt}",
                   help="the MPCC's solver: rti, the real-time iteration (QPs per step), or the full NLP by "
                        "snopt or ipopt (the setting mpcc.solver; default rti)")
    p.add_argument("--grip-change", metavar="F",
                   help="scale the plant's tire D by F in (0, 1.5] over the second half of every lap (the setting "
                        "grip_change; paper: 0.64)")
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON here")
    p.add_argument("--plot", metavar="PNG", help="plot the race here (any extension matplotlib writes)")
    p.add_argument("--meshcat", action="store_true", help="show the race live in Drake's Meshcat (prints its URL)")
    p.add_argument("--meshcat-html", metavar="FILE",
                   help="save a recorded Meshcat replay of the race as a self-contained HTML file (records "
                        "in a Meshcat on localhost, no URL printed)")
    add_configuration(p, "race")
    p.set_defaults(func=cmd_race)


def add_evaluate(sub):
    p = sub.add_parser("evaluate", help="Monte Carlo over noise realizations: first-lap RMSE of each "
                                        "controller w.r.t. the ground-truth MPCC (paper Fig. car_lap_rmse)",
                       description="Monte Carlo over noise realizations (paper Fig. car_lap_rmse). The "
                                   "configuration (a race's, with methods, realizations and checkpoints) comes from "
                                   "the settings' defaults < --config < the flags below < --set; --print-config shows "
                                   "it, and DIR/config.toml keeps it (docs/race_car.md).")
    p.add_argument("--out", metavar="DIR", help="the evaluation's directory (required; an earlier run there with "
                                                "the same configuration is resumed)")
    p.add_argument("--realizations", metavar="N", help="noise seeds seed..seed+N-1, N in 1..100000 (the setting "
                                                       "realizations; default 20)")
    p.add_argument("--workers", type=workers_arg, default=1, metavar="K",
                   help="local processes, 1..4 × the CPUs (default 1)")
    p.add_argument("--seed", metavar="S", help="the first noise seed (the setting seed; default 0)")
    p.add_argument("--methods", metavar="A,B,...", help="the controllers raced (the setting methods; default "
                                                        "ground-truth,nominal,mmpc,mmpc-gp,alpaca)")
    p.add_argument("--solver", metavar="{rti,snopt,ipopt}", help="the MPCC's solver (the setting mpcc.solver; "
                                                                 "default rti)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler (e.g. tcp://host:8786): run there")
    p.add_argument("--json", metavar="PATH", help="also write the summary as JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_configuration(p, "evaluate")
    p.set_defaults(func=cmd_evaluate)


def add_figures(sub):
    p = sub.add_parser("figures", help="regenerate the paper's figures (PNG) from this project's own runs")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the PNGs and figures.json")
    p.add_argument("--quick", action="store_true",
                   help="fewer points, the RTI solver and a 15-stage MPCC horizon: the whole set in about a minute")
    p.add_argument("--evaluate-dir", metavar="DIR",
                   help="output folder of `metampc evaluate` (its summary.json feeds the RMSE box plot; "
                        "without it that figure is skipped)")
    p.add_argument("--only", metavar="NAME[,NAME]",
                   help="only these figures: mc_trajectories, mc_neg_elbo, mc_residuals, tire_fits, tire_slips, race_laps, "
                        "rmse_boxplot, grip_change (default: all)")
    p.add_argument("--seed", type=seed_arg, default=0, help="noise seed of the race runs")
    p.add_argument("--solver", choices=("snopt", "ipopt", "rti"),
                   help="MPCC solver of the race runs (default snopt, rti with --quick)")
    p.add_argument("--json", metavar="PATH", help="also write the manifest (figures.json) here")
    p.set_defaults(func=cmd_figures)
