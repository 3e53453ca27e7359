"""The ``formatrix`` command.

    formatrix list
    formatrix show SCENARIO|FILE [--toml]
    formatrix new FILE.toml [--from SCENARIO|FILE] [--force]
    formatrix run SCENARIO|FILE --out DIR [--force] [--no-animation] [--t-end T]
    formatrix reproduce --out DIR [--force] [--no-animation] [--no-diffdrive] [--jobs N]
    formatrix bondgraph SCENARIO|FILE --out DIR [--force]
    formatrix margins SCENARIO|FILE --out DIR [--factors LIST] [--resolution R] [--t-end T]
                      [--candidates K] [--workers N | --scheduler ADDRESS]
    formatrix export-c SCENARIO|FILE --out DIR [--prefix NAME] [--force]
    formatrix plot RESULT.nc --out DIR [--force] [--animation]
    formatrix report DIR... --out FILE.html [--force] [--title TITLE]
    formatrix study STUDY|FILE --out DIR [--workers N | --scheduler ADDRESS] [--engine E] [--chunk-size N]
    formatrix study --report DIR

Exit codes: 0 success, 1 a run that did not complete (collision, solver failure,
interrupt: the partial result is still written), 2 bad input, 130 interrupted (a study keeps
its finished chunks: the same command resumes it). Errors are one line on
stderr (``formatrix: error: ...``); ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from .exceptions import FormatrixError

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2

PAPER_SCENARIOS = ("paper-leader", "paper-position-no-omega", "paper-position")


class _Reporter:
    """Progress and messages on stderr; silent with --quiet."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.tty = sys.stderr.isatty()
        self._last_decile = -1

    def info(self, msg: str) -> None:
        if not self.quiet:
            print(msg, file=sys.stderr, flush=True)

    def progress(self, label: str):
        self._last_decile = -1

        def cb(t, t_end):
            if self.quiet:
                return
            frac = min(1.0, t / t_end) if t_end else 1.0
            if self.tty:
                print(f"\r{label}: t = {t:7.2f} / {t_end:g} s ({100 * frac:5.1f} %)", end="", file=sys.stderr, flush=True)
                if frac >= 1.0:
                    print(file=sys.stderr)
            else:
                dec = int(frac * 10)
                if dec > self._last_decile:
                    self._last_decile = dec
                    print(f"{label}: t = {t:.2f} / {t_end:g} s ({100 * frac:.0f} %)", file=sys.stderr, flush=True)
        return cb


class _UsageError(FormatrixError, ValueError):
    pass


def _prepare_out(path: str, force: bool):
    """The output folder (an :class:`~formatrix._io.OutputFolder`: outputs are staged and swapped
    in as a whole at the end; with --force the previous formatrix outputs are replaced)."""
    from ._io import MANIFEST, OutputFolder

    path = os.path.abspath(path)
    if os.path.exists(path) and not os.path.isdir(path):
        raise _UsageError(f"--out {path!r} exists and is not a folder")
    if os.path.isdir(path) and [f for f in os.listdir(path) if f != MANIFEST] and not force:
        raise _UsageError(f"the output folder {path!r} exists and is not empty; use --force to replace "
                          "formatrix's outputs in it (other files are kept)")
    return OutputFolder(path)


def _overrides(args):
    """The scenario overrides of a command: ``--set KEY=VALUE`` (repeatable) and ``--t-end``."""
    from .scenarios.loader import merge_overrides, parse_assignment

    docs = [parse_assignment(a) for a in (getattr(args, "set", None) or [])]
    if getattr(args, "t_end", None) is not None:
        docs.append({"simulation": {"t_end": args.t_end}})
    return merge_overrides(*docs) if docs else None


def _load(args, rep, name=None):
    """The scenario of a command (``name`` or ``args.scenario``) with its ``--set``, ``--t-end`` and
    ``--seed`` (every random part of the scenario seeded, ``scenarios.loader.SEED_KEYS``)."""
    from .scenarios import load_scenario
    from .scenarios.loader import merge_overrides, seed_overrides

    name = args.scenario if name is None else name
    overrides = _overrides(args)
    sc = load_scenario(name, overrides=overrides)
    seed = getattr(args, "seed", None)
    if seed is None:
        return sc
    extra = seed_overrides(sc.config, seed)
    if not extra:
        rep.info(f"formatrix: --seed {seed}: {sc.name} has nothing random (no Henneberg graph, no noisy initial "
                 "positions, no [deployment]); the run is the same with any seed")
        return sc
    return load_scenario(name, overrides=merge_overrides(overrides or {}, extra))


def _write_json(path, obj):
    from ._io import write_text

    write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _bondgraph(scenario, folder):
    from .bondgraph import write_bondgraph_outputs

    cl = scenario.problem.closed_loop
    return write_bondgraph_outputs(scenario.graph, folder, coupling=cl.formation.coupling, shape=scenario.shape,
                                   damping=cl.formation.damping, masses=cl.masses, with_input=cl.external is not None,
                                   name=scenario.name)


def _prediction(scenario, rep):
    """The linearisation's convergence prediction at the target, or None (with a note) when the
    scenario has no isolated target to linearise about."""
    from .linearization import predict_convergence

    try:
        return predict_convergence(scenario)
    except FormatrixError as exc:
        rep.info(f"formatrix: no convergence prediction for {scenario.name}: {exc}")
        return None


def run_scenario(scenario, out: str, rep: _Reporter, *, animation: bool = True, shown_as: str | None = None):
    """Simulate a scenario and write result.nc, summary.json, figures/ and the animation into
    ``out`` (``shown_as``: the folder to name in messages, when ``out`` is a staging folder).

    Returns ``(result, summary, figures, animation, timings)``; timings [s] are ``simulation``,
    ``figures``, ``animation`` and ``total``, the wall-clock time of each part."""
    from .analysis import summary
    from .linearization import convergence_summary
    from .simulation import simulate

    t_start = time.perf_counter()
    timings = {"simulation": 0.0, "figures": 0.0, "animation": 0.0}
    rep.info(f"formatrix: running {scenario.name} ({scenario.problem.t_end:g} s simulated) -> {shown_as or out}")
    t0 = time.perf_counter()
    result = simulate(scenario, progress=rep.progress(scenario.name))
    wall = time.perf_counter() - t0
    if "method_choice" in result.solver_stats:          # method = "auto": say what ran, and why
        rep.info(f"formatrix: {scenario.name}: {result.method_choice}")
    timings["simulation"] = wall
    result.save(os.path.join(out, "result.nc"))
    summ = summary(result, wall_time_s=wall)
    if scenario.problem.deployment is not None:
        import dataclasses

        import numpy as np

        rep.info(f"formatrix: running {scenario.name} with the continuous law, for comparison")
        cont = simulate(dataclasses.replace(scenario.problem, deployment=None))
        k = min(result.t.size, cont.t.size) - 1
        summ["deployment"] = {**result.solver_stats["deployment"],
                              "final_deviation_from_continuous_m": float(np.max(np.linalg.norm(
                                  result.positions[k] - cont.positions[k], axis=1))),
                              "compared_at_s": float(result.t[k])}
    # an interrupted run ends at once with what it has: no linearisation (with JAX, 2-3 s to import and
    # compile in a fresh process; `formatrix show` prints the prediction, a property of the scenario)
    prediction = None if result.status == "interrupted" else _prediction(scenario, rep)
    summ["convergence"] = convergence_summary(prediction, result)
    _write_json(os.path.join(out, "summary.json"), summ)
    figures = []
    if scenario.outputs.get("figures", True):
        from .plots import plot_slowest_mode, write_figures

        t0 = time.perf_counter()
        figures = write_figures(result, os.path.join(out, "figures"))
        t_last = float(result.t[-1])
        for ts in scenario.problem.snapshot_times:
            if ts > t_last + 1e-9:
                rep.info(f"formatrix: no plane snapshot at t = {ts:g} s for {scenario.name}: the run ends at "
                         f"{t_last:g} s" + ("" if result.success else f" ({result.status})"))
        if prediction is not None and result.positions.shape[2] == 2:
            from .plots import _save

            fig = plot_slowest_mode(prediction, name=scenario.name)
            figures.append(_save(fig, os.path.join(out, "figures", "slowest_mode.png"), 150))
        timings["figures"] = time.perf_counter() - t0
    anim = None
    if animation and scenario.outputs.get("animation", True) and result.positions.shape[2] not in (2, 3):
        rep.info(f"formatrix: no animation for {scenario.name}: it is drawn in the plane or in space, the team moves in d = {result.positions.shape[2]}")
    elif animation and scenario.outputs.get("animation", True):
        from .animation import write_animation

        rep.info(f"formatrix: writing the animation of {scenario.name}")
        t0 = time.perf_counter()
        o = scenario.outputs
        anim = write_animation(result, os.path.join(out, "animation"), fps=o["animation_fps"],
                               speed=o.get("animation_speed"), dpi=o["animation_dpi"])
        timings["animation"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    return result, summ, figures, anim, timings


def _timing_text(timings) -> str:
    parts = [f"{k} {timings[k]:.1f} s" for k in ("simulation", "figures", "animation") if timings.get(k)]
    return f"{timings['total']:.1f} s" + (f" ({', '.join(parts)})" if parts else "")


def _cmd_list(args, rep):
    from .scenarios import list_scenarios
    from .studies import list_studies

    for name, desc in list_scenarios().items():
        print(f"{name:28s} {desc}")
    print("\n# studies (formatrix study NAME --out DIR)")
    for name, desc in list_studies().items():
        print(f"{name:28s} {desc}")
    return EXIT_OK


def _duration(s: float) -> str:
    if not s == s or s == float("inf"):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def _study_progress(rep, name):
    state = {"last": 0.0}

    def cb(info):
        now = time.perf_counter()
        if rep.quiet or (now - state["last"] < 2.0 and info["done"] < info["total"]):
            return
        state["last"] = now
        counts = ", ".join(f"{k} {v}" for k, v in info["counts"].items() if v)
        rep.info(f"study {name}: {info['done']}/{info['total']} runs ({100 * info['done'] / info['total']:.0f} %), "
                 f"{info['rate']:.3g} runs/s, ETA {_duration(info['eta_s'])}; {counts}")
    return cb


def _study(args):
    """The study of ``formatrix study`` with ``--engine``, ``--chunk-size`` and ``--seed`` applied."""
    import dataclasses

    from .studies import load_study

    study = load_study(args.study, engine=args.engine, chunk_size=args.chunk_size)
    if args.seed is None:
        return study
    if args.seed < 0:
        raise _UsageError(f"--seed must be an integer >= 0, got {args.seed}")
    return dataclasses.replace(study, seed=args.seed)


def _cmd_study(args, rep):
    from .studies import run_study
    from .studies.summary import format_summary, write_study_outputs

    if args.report is not None:
        if args.study is not None or args.out is not None:
            raise _UsageError("--report DIR redraws an existing study's outputs; give no STUDY and no --out with it")
        summary, _ = write_study_outputs(args.report)
        print(format_summary(summary))
        rep.info(f"formatrix: summary.json, figures/ and report.html redrawn in {args.report}")
        return EXIT_OK
    if args.study is None or args.out is None:
        raise _UsageError("formatrix study needs STUDY|FILE and --out DIR (or --report DIR)")
    if args.scheduler is not None and args.workers is not None:
        raise _UsageError("--workers sizes the local cluster; with --scheduler the cluster is yours, give one of them")
    if args.workers is not None and args.workers < 1:
        raise _UsageError(f"--workers must be >= 1, got {args.workers}")
    study = _study(args)
    where = args.scheduler or f"a local cluster of {args.workers or os.cpu_count()} processes"
    rep.info(f"formatrix: study {study.name}: {study.n_runs} runs in {study.n_chunks} chunks of {study.chunk_size} "
             f"({study.engine} engine) on {where} -> {os.path.abspath(args.out)}")
    try:
        res = run_study(study, out=args.out, scheduler=args.scheduler, workers=args.workers,
                        progress=_study_progress(rep, study.name), force=args.force)
    except KeyboardInterrupt:
        print(f"formatrix: study {study.name} interrupted; finished chunks are kept in {args.out}/runs, "
              "run the same command to resume", file=sys.stderr)
        return 130
    if res.chunks_kept:
        rep.info(f"formatrix: resumed: {res.chunks_kept} finished chunks kept, {res.chunks_run} run now")
    if res.chunks_run:
        rep.info(f"formatrix: {res.chunks_run} chunks in {res.wall_time_s:.1f} s "
                 f"({(res.n_runs * res.chunks_run / study.n_chunks) / res.wall_time_s:.3g} runs/s)")
    summary, _ = write_study_outputs(args.out, figures=not args.no_figures)
    print(format_summary(summary))
    rep.info(f"formatrix: table runs/, summary.json, figures/ and report.html in {os.path.abspath(args.out)}")
    return EXIT_OK


def _cmd_show(args, rep):
    from .rigidity import rigidity_report
    from .scenarios import load_scenario

    sc = load_scenario(args.scenario, overrides=_overrides(args))
    if args.toml:
        print(f"# {sc.name}: the fully resolved scenario (formatrix show --toml {args.scenario}); it loads as is")
        print(sc.to_toml(), end="")
        return EXIT_OK
    print(f"# scenario {sc.name} ({sc.source})")
    if sc.description:
        print(f"# {sc.description}")
    print(json.dumps(sc.config, indent=2, default=_json_default))
    ini = sc.problem.initial
    if sc.shape is not None:
        print("\n# rigidity at the desired shape r*")
        print(rigidity_report(sc.shape, sc.graph))
    print("\n# rigidity at the initial positions r(0)")
    print(rigidity_report(ini.positions, sc.graph))
    pred = _prediction(sc, rep)
    if pred is not None:
        print("\n# convergence predicted by the linearisation at the target (fx.predict_convergence)")
        print(pred.describe())
    return EXIT_OK


def _cmd_new(args, rep):
    from ._io import write_text
    from .scenarios.loader import load_scenario
    from .scenarios.template import TEMPLATE, new_scenario_text

    target = os.path.abspath(args.file)
    if not target.endswith(".toml"):
        raise _UsageError(f"{args.file!r}: a scenario file's name ends in .toml")
    if os.path.isdir(target):
        raise _UsageError(f"{args.file!r} is a folder; give the scenario's file name (e.g. my-team.toml)")
    if os.path.exists(target) and not args.force:
        raise _UsageError(f"{args.file!r} exists; use --force to replace it")
    text = new_scenario_text(args.source)
    write_text(target, text)
    sc = load_scenario(target)          # what was written loads as is
    rep.info(f"formatrix: wrote {args.file} ({sc.name}: {sc.graph.n} agents, {sc.graph.m} edges, "
             f"{sc.problem.t_end:g} s, from {args.source or TEMPLATE}); run it with: formatrix run {args.file} --out DIR")
    return EXIT_OK


def _cmd_run(args, rep):
    t_start = time.perf_counter()
    sc = _load(args, rep)
    with _prepare_out(args.out, args.force) as out:
        result, summ, figures, anim, timings = run_scenario(sc, out.staging, rep, animation=not args.no_animation,
                                                            shown_as=out.path)
    timings["total"] = time.perf_counter() - t_start
    if not result.success:
        print(f"formatrix: run {sc.name} stopped early ({result.status}): {result.message}; "
              f"partial result in {os.path.join(out.path, 'result.nc')}", file=sys.stderr)
        return EXIT_FAILED
    rep.info(f"formatrix: {sc.name} done in {_timing_text(timings)}: {len(figures)} figures"
             + (f", animation {os.path.basename(anim)}" if anim else "") + f" in {out.path}")
    return EXIT_OK


def _cmd_bondgraph(args, rep):
    from .scenarios import load_scenario

    sc = load_scenario(args.scenario)
    with _prepare_out(args.out, args.force) as out:
        paths = _bondgraph(sc, out.staging)
    for p in (paths.values() if isinstance(paths, dict) else paths):
        rep.info(f"formatrix: wrote {out.final(p)}")
    return EXIT_OK


def _reproduce_one(name: str, out: str, shown_as: str, quiet: bool, animation: bool, overrides: dict | None = None,
                   rep: _Reporter | None = None):
    """One paper scenario of ``reproduce``: its run (with ``overrides``: ``--set``, ``--seed``), outputs
    and bond graph in ``out/name`` (``shown_as/name`` in messages); returns ``(report entry, whether the
    run completed)``. Runs in a worker process with ``--jobs`` (then with its own reporter)."""
    from .report import scenario_entry
    from .scenarios import load_scenario

    rep = rep if rep is not None else _Reporter(quiet)
    sc = load_scenario(name, overrides=overrides)
    folder = os.path.join(out, name)
    os.makedirs(folder, exist_ok=True)
    result, summ, figures, anim, _ = run_scenario(sc, folder, rep, animation=animation,
                                                  shown_as=os.path.join(shown_as, name))
    links = [("result.nc", f"{name}/result.nc"), ("summary.json", f"{name}/summary.json")]
    if anim:
        links.append((os.path.basename(anim), f"{name}/{os.path.basename(anim)}"))
    picture = None
    try:
        bg = _bondgraph(sc, os.path.join(folder, "bondgraph"))
        picture = bg.get("png")                                  # embedded in the report; the rest linked
        links += [(f"bond graph: {os.path.basename(p)}", os.path.relpath(p, out)) for k, p in bg.items() if k != "png"]
    except ImportError:
        pass
    entry = scenario_entry(name, result, config=sc.config, summary=summ, figures=figures, links=links,
                           bondgraph=picture, closed_loop=sc.problem.closed_loop)
    return entry, result.success


def paper_study(folder, rep, runs: int, *, t_end: float | None = None, workers: int | None = None,
                engine: str | None = None, client=None, seed: int | None = None):
    """The study section of ``formatrix reproduce``: ``paper-leader-robustness`` with ``runs``
    runs per perturbation scale (``t_end`` replaces its horizon, ``engine`` its engine, ``seed`` its
    seed), on a
    local cluster of ``workers`` processes (or ``client``'s cluster), written to ``folder``;
    returns its report entry."""
    import dataclasses

    from .studies import load_study, run_study
    from .studies.summary import format_summary, write_study_outputs

    study = load_study("paper-leader-robustness", engine=engine)
    config = study.scenario_config
    if t_end is not None:
        config = {**config, "simulation": {**config.get("simulation", {}), "t_end": float(t_end)}}
    study = dataclasses.replace(study, runs=runs, scenario_config=config, seed=study.seed if seed is None else seed)
    rep.info(f"formatrix: study {study.name}: {study.n_runs} runs ({study.engine} engine) -> {folder}")
    run_study(study, client, out=folder, workers=workers, progress=_study_progress(rep, study.name), force=True)
    summary, entry = write_study_outputs(folder, link_prefix=os.path.basename(folder) + "/")
    rep.info(format_summary(summary))
    return entry


def drive_section(out: str, folder: str, rep, overrides: dict | None = None):
    """The differential-drive section of ``formatrix reproduce``: ``paper-leader-diffdrive`` and
    ``paper-position-diffdrive`` run (numpy) and compared with the omni runs saved in ``out``
    (``docs/diffdrive.md``); their results, ``comparison.json`` and ``comparison.png`` in
    ``folder``; returns the report entry."""
    from .drives import TOLERANCE_M, drive_metrics, plot_drive_comparison
    from .report import Claim, ReportEntry
    from .scenarios import load_scenario
    from .simulation import Result, simulate

    os.makedirs(folder, exist_ok=True)
    pairs, claims, table = [], [], {}
    for omni_name in ("paper-leader", "paper-position"):
        name = f"{omni_name}-diffdrive"
        omni = Result.load(os.path.join(out, omni_name, "result.nc"))
        omni_row = drive_metrics(omni, load_scenario(omni_name, overrides=overrides).problem.closed_loop.plant)
        sc = load_scenario(name, overrides=overrides)
        rep.info(f"formatrix: {name}: simulating {sc.problem.t_end:g} s (numpy engine)")
        res = simulate(sc.problem)
        res.save(os.path.join(folder, f"{name}.nc"))
        row = drive_metrics(res, sc.problem.closed_loop.plant)
        table[omni_name], table[name] = omni_row, row

        def conv(r):
            return "not within the run" if r["time_to_converge_s"] is None else f"{r['time_to_converge_s']:.3g} s"
        measured = (f"converged (max |z̃| and the controller's error < {TOLERANCE_M:g}) at {conv(row)} (omni {conv(omni_row)}); "
                    f"final max |z̃| {row['final_formation_error_m']:.2g} m (omni {omni_row['final_formation_error_m']:.2g} m); "
                    f"peak wheel speed {row['peak_wheel_speed_rad_s']:.3g} rad/s (omni {omni_row['peak_wheel_speed_rad_s']:.3g} rad/s); "
                    f"min pair distance {row['min_pair_distance_m']:.3f} m")
        claims.append(Claim(name, f"the {omni_name} scenario converges with differential-drive bases", measured,
                            res.success and row["time_to_converge_s"] is not None))
        pairs.append((omni_name, omni, res))
    fig = plot_drive_comparison(pairs)
    png = os.path.join(folder, "comparison.png")
    fig.savefig(png, dpi=110)
    with open(os.path.join(folder, "comparison.json"), "w") as f:
        json.dump({"tolerance_m": TOLERANCE_M, "runs": table}, f, indent=1)
        f.write("\n")
    return ReportEntry("diffdrive", "Differential drives against omni-wheel bases",
                       "The paper's two scenarios with differential-drive bases: the formation laws act on each "
                       "robot's hand point, feedback-linearised (docs/diffdrive.md).",
                       figures=(png,), claims=tuple(claims),
                       links=tuple((f"{n}.nc", f"{os.path.basename(folder)}/{n}.nc") for n in
                                   ("paper-leader-diffdrive", "paper-position-diffdrive")))


def _cmd_reproduce(args, rep):
    from .report import write_report

    if args.jobs < 1:
        raise _UsageError(f"--jobs must be at least 1, got {args.jobs}")
    if args.study_runs < 0:
        raise _UsageError(f"--study-runs must be >= 0 (0: no study section), got {args.study_runs}")
    t_start = time.perf_counter()
    with _prepare_out(args.out, args.force) as folder_out:
        out = folder_out.staging
        overrides = _overrides(args)
        work = [(name, out, folder_out.path, args.quiet, not args.no_animation, overrides) for name in PAPER_SCENARIOS]
        if args.jobs == 1:
            done = [_reproduce_one(*w, rep=rep) for w in work]
        else:
            import concurrent.futures
            import multiprocessing

            # this process runs the first scenario and jobs - 1 worker processes the others: one
            # interpreter fewer to start; with --jobs 2 the two position scenarios (one closed-loop
            # structure) share a worker. Fresh interpreters ("spawn"): forking a process that runs
            # threads (JAX, BLAS) is unsafe
            with concurrent.futures.ProcessPoolExecutor(max_workers=min(args.jobs - 1, len(work) - 1),
                                                        mp_context=multiprocessing.get_context("spawn")) as pool:
                rest = [pool.submit(_reproduce_one, *w) for w in work[1:]]
                done = [_reproduce_one(*work[0], rep=rep)] + [f.result() for f in rest]
        entries = [entry for entry, _ in done]
        failed = [name for name, (_, ok) in zip(PAPER_SCENARIOS, done) if not ok]
        if not args.no_diffdrive:
            entries.append(drive_section(out, os.path.join(out, "diffdrive"), rep, overrides))
        if args.study_runs:
            entries.append(paper_study(os.path.join(out, "study"), rep, args.study_runs, seed=args.seed))
        staged = write_report(entries, os.path.join(out, "report.html"),
                              title="formatrix: the paper's scenarios reproduced")
    path = folder_out.final(staged)
    rep.info(f"formatrix: report written to {path} in {time.perf_counter() - t_start:.1f} s")
    if failed:
        print(f"formatrix: {len(failed)} run(s) stopped early: {', '.join(failed)}; see {path}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _cmd_plot(args, rep):
    from .plots import write_figures
    from .simulation import Result

    t_start = time.perf_counter()
    if not os.path.isfile(args.result):
        raise _UsageError(f"no result file {args.result!r} (a result.nc that `formatrix run` wrote)")
    inside = os.path.commonpath([os.path.abspath(args.out), os.path.abspath(args.result)]) == os.path.abspath(args.out)
    if inside:
        raise _UsageError(f"--out {args.out!r} holds the result itself; give another folder (replacing its outputs "
                          "would remove the result)")
    result = Result.load(args.result)
    anim = None
    with _prepare_out(args.out, args.force) as out:
        figures = write_figures(result, os.path.join(out.staging, "figures"))
        if args.animation:
            from .animation import write_animation

            o = result.config.get("outputs", {})      # the run's own animation settings, else the defaults
            anim = write_animation(result, os.path.join(out.staging, "animation"),
                                   **{k: o[f"animation_{k}"] for k in ("fps", "speed", "dpi") if f"animation_{k}" in o})
    rep.info(f"formatrix: {len(figures)} figures" + (f" and {os.path.basename(anim)}" if anim else "")
             + f" in {out.path} ({time.perf_counter() - t_start:.1f} s)")
    return EXIT_OK


def _cmd_report(args, rep):
    from .report import entry_from_folder, write_report

    target = os.path.abspath(args.out)
    if os.path.isdir(target):
        raise _UsageError(f"--out {target!r} is a folder; give the report's file name (e.g. report.html)")
    if os.path.exists(target) and not args.force:
        raise _UsageError(f"{target!r} exists; use --force to replace it")
    entries = [entry_from_folder(d, report_dir=os.path.dirname(target)) for d in args.folders]
    names = [e.name for e in entries]
    if len(set(names)) != len(names):
        raise _UsageError(f"two folders have the same name {next(n for n in names if names.count(n) > 1)!r}; "
                          "the report's sections need distinct ones")
    path = write_report(entries, target, title=args.title)
    rep.info(f"formatrix: report of {len(entries)} run(s) written to {path}")
    return EXIT_OK


def _cmd_margins(args, rep):
    from .margins import FACTORS, margins
    from .plots import _save, plot_margins
    from .scenarios import load_scenario

    factors = [f.strip() for f in args.factors.split(",") if f.strip()]
    unknown = [f for f in factors if f not in FACTORS]
    if unknown:
        raise _UsageError(f"unknown factor {unknown[0]!r} in --factors; factors: {', '.join(FACTORS)}")
    if args.workers is not None and args.scheduler is not None:
        raise _UsageError("--workers sizes the local cluster; with --scheduler the cluster is yours, give one of them")
    sc = load_scenario(args.scenario, overrides=_overrides(args))
    t_start = time.perf_counter()

    def progress(factor, value, ok):
        at = "the base deployment" if value is None else f"{factor} = {value:.4g}"
        rep.info(f"formatrix: {sc.name}: {at}: {'converges' if ok else 'does not converge'}")

    found = margins(sc, factors=factors, resolution=args.resolution, candidates=args.candidates,
                    scheduler=args.scheduler, workers=args.workers, progress=progress)
    with _prepare_out(args.out, args.force) as out:
        _write_json(os.path.join(out.staging, "margins.json"), {"scenario": sc.name, **found})
        _save(plot_margins(found, name=sc.name), os.path.join(out.staging, "margins.png"), 150)
    for f in factors:
        rep.info(f"formatrix: {f} margin: {found[f]['margin']} ({found[f]['n_runs']} runs, {found[f]['rounds']} rounds)")
    rep.info(f"formatrix: margins of {sc.name} in {out.path} ({found['n_runs']} runs on {found['workers']} workers, "
             f"{time.perf_counter() - t_start:.1f} s)")
    return EXIT_OK


def _cmd_export_c(args, rep):
    from .control import generate_c
    from .scenarios import load_scenario

    sc = load_scenario(args.scenario, overrides=_overrides(args))
    code = generate_c(sc, prefix=args.prefix)
    with _prepare_out(args.out, args.force) as out:
        code.write(out.staging)
    local = "team and per-robot functions" if code.neighbours is not None else f"team function ({code.not_local})"
    rep.info(f"formatrix: C controller of {sc.name} ({local}) in {out.path}: {code.prefix}.h, {code.prefix}.c, README.md")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    # --quiet / --debug work before or after the command; SUPPRESS keeps a sub-command's
    # default from overwriting a value given before it
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--quiet", "-q", action="store_true", default=argparse.SUPPRESS, help="no progress or messages on stderr")
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the full traceback on errors")
    p = argparse.ArgumentParser(prog="formatrix",
                                description="Energy-based formation control of multi-robot systems (Formation Matrix, CbI).")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress or messages on stderr")
    p.add_argument("--debug", action="store_true", help="show the full traceback on errors")
    from . import __version__

    p.add_argument("--version", action="version", version=f"formatrix {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    s = sub.add_parser("list", parents=[common], help="list the built-in scenarios")
    s.set_defaults(func=_cmd_list)
    s = sub.add_parser("show", parents=[common], help="print a scenario's resolved configuration and rigidity analysis")
    s.add_argument("scenario", metavar="SCENARIO|FILE")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key (TOML value), e.g. --set ecb.mu=12 (repeatable)")
    s.add_argument("--toml", action="store_true",
                   help="print the fully resolved scenario as TOML (defaults and generated edges written out)")
    s.set_defaults(func=_cmd_show)
    s = sub.add_parser("new", parents=[common], help="write a complete, commented scenario file to start from",
                       description="Write a complete scenario file that runs as is: the commented four-robot team "
                       "(default) or, with --from, any scenario fully resolved, the meaning of each key beside it. "
                       "Exit codes: 0 written, 2 the file exists (without --force) or --from is not a scenario.")
    s.add_argument("file", metavar="FILE.toml")
    s.add_argument("--from", dest="source", default=None, metavar="SCENARIO|FILE",
                   help="start from this built-in or file (default: the four-robots template)")
    s.add_argument("--force", action="store_true", help="replace an existing file")
    s.set_defaults(func=_cmd_new)
    s = sub.add_parser("run", parents=[common], help="simulate a scenario; write result.nc, summary.json, figures, animation")
    s.add_argument("scenario", metavar="SCENARIO|FILE")
    s.add_argument("--out", required=True, metavar="DIR", help="output folder")
    s.add_argument("--force", action="store_true", help="replace the formatrix outputs of an existing folder (other files are kept)")
    s.add_argument("--no-animation", action="store_true", help="skip the animation")
    s.add_argument("--t-end", type=float, default=None, metavar="T", help="override the horizon [s]")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key (TOML value), e.g. --set ecb.mu=12 (repeatable)")
    s.add_argument("--seed", type=int, default=None, metavar="N",
                   help="seed every random part of the scenario (Henneberg graph, noisy initial positions, "
                   "[deployment] noise and losses; docs/scenarios.md)")
    s.set_defaults(func=_cmd_run)
    s = sub.add_parser("reproduce", parents=[common], help="run the paper's three scenarios and write DIR/report.html")
    s.add_argument("--out", required=True, metavar="DIR")
    s.add_argument("--force", action="store_true")
    s.add_argument("--no-animation", action="store_true")
    s.add_argument("--jobs", "-j", type=int, default=1, metavar="N",
                   help="run the scenarios in N processes, this one and N - 1 workers (default 1: one after "
                        "the other)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key (TOML value), e.g. --set ecb.mu=12 (repeatable)")
    s.add_argument("--no-diffdrive", action="store_true",
                   help="skip the section comparing differential drives with the omni bases")
    s.add_argument("--study-runs", type=int, default=50, metavar="N",
                   help="runs per perturbation scale of the paper-leader-robustness study section (0: none)")
    s.add_argument("--seed", type=int, default=None, metavar="N",
                   help="seed of the study section (its perturbations; the paper scenarios have nothing random)")
    s.set_defaults(func=_cmd_reproduce)
    s = sub.add_parser("plot", parents=[common], help="draw the figures (and optionally the animation) of a saved result")
    s.add_argument("result", metavar="RESULT.nc")
    s.add_argument("--out", required=True, metavar="DIR", help="output folder (figures/ and the animation)")
    s.add_argument("--force", action="store_true", help="replace the formatrix outputs of an existing folder")
    s.add_argument("--animation", action="store_true", help="also write the animation")
    s.set_defaults(func=_cmd_plot)
    s = sub.add_parser("report", parents=[common], help="one HTML report from the output folders of saved runs")
    s.add_argument("folders", nargs="+", metavar="DIR", help="folders written by `formatrix run` (or `plot`)")
    s.add_argument("--out", required=True, metavar="FILE", help="the report's file, e.g. report.html")
    s.add_argument("--force", action="store_true", help="replace an existing report file")
    s.add_argument("--title", default="formatrix: runs", help="the page's title")
    s.set_defaults(func=_cmd_report)
    s = sub.add_parser("margins", parents=[common], help="robustness margins of the sampled controller (delay, rate, noise, loss)")
    s.add_argument("scenario", metavar="SCENARIO|FILE")
    s.add_argument("--out", required=True, metavar="DIR", help="output folder (margins.json, margins.png)")
    s.add_argument("--force", action="store_true", help="replace the formatrix outputs of an existing folder")
    s.add_argument("--factors", default="delay,rate,noise_position,loss", metavar="LIST",
                   help="comma-separated factors (default all four)")
    s.add_argument("--resolution", type=float, default=0.05, metavar="R", help="relative width of the final bracket")
    s.add_argument("--candidates", type=int, default=None, metavar="K",
                   help="values of a factor run at once per round (default: the workers shared among the factors, >= 1; 1: bisection)")
    s.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the local Dask cluster (default: one per core)")
    s.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="connect to an existing Dask scheduler (e.g. tcp://10.0.0.5:8786) instead")
    s.add_argument("--t-end", type=float, default=None, metavar="T", help="override the horizon [s]")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key (TOML value), e.g. --set ecb.mu=12 (repeatable)")
    s.set_defaults(func=_cmd_margins)
    s = sub.add_parser("export-c", parents=[common], help="write the team's controller as dependency-free C99 "
                       "(PREFIX.h, PREFIX.c, README.md) for firmware")
    s.add_argument("scenario", metavar="SCENARIO|FILE")
    s.add_argument("--out", required=True, metavar="DIR", help="output folder")
    s.add_argument("--prefix", default=None, metavar="NAME",
                   help="prefix of the C names and files (default: the scenario's name, e.g. paper_leader)")
    s.add_argument("--force", action="store_true", help="replace the formatrix outputs of an existing folder")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key (TOML value), e.g. --set ecb.mu=12 (repeatable)")
    s.set_defaults(func=_cmd_export_c)
    s = sub.add_parser("bondgraph", parents=[common], help="write the IPS bond graph (JSON, DOT, picture, equations)")
    s.add_argument("scenario", metavar="SCENARIO|FILE")
    s.add_argument("--out", required=True, metavar="DIR")
    s.add_argument("--force", action="store_true")
    s.set_defaults(func=_cmd_bondgraph)
    s = sub.add_parser("study", parents=[common], help="run a study (many runs, outcome classes) on Dask; "
                       "write the Parquet table, summary.json, figures, report.html",
                       description="Run a study file (or a built-in study) as chunks of runs on Dask. A rerun "
                       "with the same --out resumes: finished chunks are kept. Exit codes: 0 done, 2 bad input, "
                       "130 interrupted (finished chunks kept).")
    s.add_argument("study", nargs="?", metavar="STUDY|FILE", help="a built-in study name or a study TOML file")
    s.add_argument("--out", metavar="DIR", help="output folder (study.json, runs/, summary.json, figures/, report.html)")
    s.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the local cluster (default: one per core)")
    s.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="connect to an existing Dask scheduler (e.g. tcp://10.0.0.5:8786) instead")
    s.add_argument("--engine", choices=("auto", "numpy", "jax"), default=None,
                   help="replace the study's engine (auto: jax when installed)")
    s.add_argument("--chunk-size", type=int, default=None, metavar="N", help="runs per task")
    s.add_argument("--seed", type=int, default=None, metavar="N",
                   help="replace the study's seed (run q draws from SeedSequence(seed, spawn_key=(q,)))")
    s.add_argument("--force", action="store_true", help="start over in a folder of another study")
    s.add_argument("--no-figures", action="store_true", help="write the table and summary.json only")
    s.add_argument("--report", default=None, metavar="DIR",
                   help="redraw summary.json, figures and report.html of DIR from its Parquet table")
    s.set_defaults(func=_cmd_study)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    rep = _Reporter(args.quiet)
    try:
        return args.func(args, rep)
    except BrokenPipeError:
        # the reader of our stdout went away (`formatrix show X | head`): not an error of ours
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return EXIT_OK
    except (FormatrixError, ValueError, TypeError, OSError) as exc:
        if args.debug:
            raise
        kind = "error" if isinstance(exc, (FormatrixError, OSError)) else "internal error"
        print(f"formatrix: {kind}: {exc}", file=sys.stderr)
        return EXIT_USAGE if isinstance(exc, FormatrixError) or isinstance(exc, OSError) else EXIT_FAILED
    except KeyboardInterrupt:
        print("formatrix: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
