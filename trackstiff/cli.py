"""``trackstiff``: the command line of outputs.md.

Every command takes ``--warehouse W`` (default ``$TRACKSTIFF_WAREHOUSE``, else ``./warehouse``).
A user mistake (bad input, a read-only warehouse) ends with one line on stderr and exit status
2; a survey that fails to process otherwise (a full disk) ends with its one-line reason and exit
status 1. Prefect's own log lines stay off the console unless ``--verbose``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

from pipeline.errors import TrackstiffError, system_problem

EXIT_USER_ERROR = 2
EXIT_FAILED = 1
REPO_ROOT = Path(__file__).resolve().parent.parent
SAMPLES = REPO_ROOT / "data_samples"


def _warehouse_arg(p: argparse.ArgumentParser) -> None:
    from pipeline.warehouse import default_warehouse

    p.add_argument("--warehouse", type=Path, default=default_warehouse(),
                   help="warehouse folder (default $TRACKSTIFF_WAREHOUSE or ./warehouse)")
    p.add_argument("--verbose", action="store_true", default=argparse.SUPPRESS,
                   help="show Prefect's log lines and full warnings")


def _writable(warehouse: Path) -> None:
    """One line now, before Prefect starts, if the warehouse cannot be written."""
    import tempfile

    try:
        warehouse.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=warehouse).close()
    except OSError as exc:
        raise system_problem(exc) or TrackstiffError(f"{warehouse}: cannot be written "
                                                     f"({exc.strerror or exc})") from None


def _exit_code(state) -> int:
    from flows.survey import USER_ERROR

    return EXIT_USER_ERROR if state.name == USER_ERROR else EXIT_FAILED


def _warn(survey_id: str, warnings_: list[str]) -> None:
    for w in warnings_:
        print(f"trackstiff: {survey_id}: warning: {w}", file=sys.stderr)


def _effects(value: str | None) -> list[str]:
    return [e.strip() for e in value.split(",") if e.strip()] if value else []


def _modules(values: list[str] | None) -> list[str]:
    """``--effects-module`` values: files made absolute (flow tasks may run elsewhere)."""
    return [str(Path(v).resolve()) if v.endswith(".py") or Path(v).exists() else v
            for v in values or []]


def _check_options(inversion: str, effects: list[str], modules: list[str]) -> None:
    """Unknown effects, bad parameters and broken effect modules stop here, in one line,
    before Prefect starts."""
    from pipeline.chain import ChainOptions

    ChainOptions(inversion, tuple(effects), effect_modules=tuple(modules))


def _say(msg: str) -> None:
    print(msg, flush=True)


def cmd_run(args: argparse.Namespace) -> int:
    from flows.survey import process_survey
    from pipeline.survey import open_survey

    open_survey(args.survey_dir)  # fail fast, before Prefect starts, on a broken folder
    effects, modules = _effects(args.effects), _modules(args.effects_module)
    _check_options(args.inversion, effects, modules)
    _writable(args.warehouse)
    state = process_survey(str(args.survey_dir), str(args.warehouse), args.inversion, effects,
                           force=args.force, effect_modules=modules, return_state=True)
    if state.is_failed():
        print(f"trackstiff: {state.message}", file=sys.stderr)
        return _exit_code(state)
    res = state.result()
    _warn(res["survey_id"], res.get("warnings", []))
    _say(f"{res['survey_id']}: {res['status']} -> {args.warehouse}")
    return 0


def _process_inbox(inbox: Path, warehouse: Path, inversion: str, effects: list[str]) -> int:
    from flows.nightly import nightly_flow, scan_inbox
    from pipeline.chain import ChainOptions

    t0 = time.perf_counter()
    items = scan_inbox(inbox, warehouse, ChainOptions(inversion, tuple(effects)))
    todo = [i for i in items if i.status in ("new", "changed")]
    n_unchanged = sum(i.status == "unchanged" for i in items)
    n_failed = n_other = 0  # refused for their input; failed otherwise
    for item in items:
        if item.status == "unchanged":
            _say(f"{item.survey_id}: unchanged, skipped")
        elif item.status == "error":
            n_failed += 1
            print(f"trackstiff: {item.message}", file=sys.stderr)
    n_done = 0
    if todo:
        _writable(warehouse)
        for r in nightly_flow([str(i.folder) for i in todo], str(warehouse), inversion, effects):
            if r["status"] == "failed":
                n_failed += 1
                n_other += not r.get("user_error", False)
                print(f"trackstiff: {r['message']}", file=sys.stderr)
            else:
                n_done += 1
                _warn(r["survey_id"], r.get("warnings", []))
                _say(f"{r['survey_id']}: {r['status']}")
    _say(f"{n_done} published, {n_unchanged} unchanged, {n_failed} failed, "
         f"in {time.perf_counter() - t0:.1f} s")
    return EXIT_FAILED if n_other else EXIT_USER_ERROR if n_failed else 0


def cmd_nightly(args: argparse.Namespace) -> int:
    return _process_inbox(args.inbox, args.warehouse, args.inversion, _effects(args.effects))


def cmd_serve(args: argparse.Namespace) -> int:
    from flows.serve import serve_inbox

    serve_inbox(args.inbox, args.warehouse, args.cron, args.timezone, args.name,
                args.inversion, _effects(args.effects))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from pipeline.warehouse import connect_readonly

    if not SAMPLES.is_dir():
        raise TrackstiffError(f"{SAMPLES}: bundled samples not found")
    _say(f"Processing the bundled sample surveys in {SAMPLES} into {args.warehouse} ...")
    status = _process_inbox(SAMPLES, args.warehouse, "winkler", [])
    con = connect_readonly(args.warehouse)
    _say("\nPublished surveys:")
    con.sql("select survey_id, line_id, round(km, 2) as km, n_samples, n_rejected, "
            "alignment_quality, round(geometry_offset_m, 2) as geometry_offset_m "
            "from surveys order by survey_id").show()
    _say("Stiffness by survey and rail:")
    con.sql("select survey_id, rail, count(*) as samples, "
            "round(median(u_MPa), 1) as median_u_MPa, "
            "round(median(KE_kN_per_mm), 1) as median_KE_kN_per_mm "
            "from stiffness group by all order by all").show()
    _say("Anomalies by survey and kind (thresholds: pipeline/thresholds.toml):")
    con.sql("select survey_id, kind, count(*) as stretches, min(feature) as a_nearest_feature "
            "from anomalies group by all order by all").show()
    _say("Quarantined rows by file (first 10):")
    con.sql("select survey_id, file, row, \"column\", reason from rejected "
            "order by survey_id, file, row limit 10").show()
    _say(f"Ask more with: .venv/bin/trackstiff sql \"select ...\" --warehouse {args.warehouse}")
    _say(f"The seed paper's figures, reproduced on a synthetic survey: {REPO_ROOT / 'docs'}"
         "/figures.md")
    report = _demo_report(args.warehouse, con)
    if report:
        _say(f"The HTML report of {report.stem.removeprefix('report-')}: {report}")
    if status:
        _say("(The deliberately broken sample survey is refused above; that is expected.)")
    return 0


def _demo_report(warehouse: Path, con) -> Path | None:
    """The report of the clean sample survey (else the first), into the warehouse folder."""
    from pipeline.report import ReportOptions, build_report, write_report

    ids = [r[0] for r in con.sql("select survey_id from surveys order by survey_id").fetchall()]
    if not ids:
        return None
    sid = "TS-CLEAN" if "TS-CLEAN" in ids else ids[0]
    text = build_report(warehouse, sid, options=ReportOptions(seed_figures=False))
    return write_report(text, Path(warehouse) / f"report-{sid}.html")


def cmd_synth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from pipeline.synth import parse_hidden, synth_survey

    try:
        hidden, params = parse_hidden(args.hidden) if args.hidden else (None, None)
        with tqdm(total=100, desc="synth", unit="%", disable=args.quiet) as bar:
            def progress(stage: str, fraction: float) -> None:
                bar.n = int(round(100 * fraction))
                bar.set_postfix_str(stage)
                bar.refresh()

            folder = synth_survey(args.out_dir, km=args.km, seed=args.seed, hidden=hidden,
                                  hidden_params=params, noise_mm=args.noise_mm,
                                  survey_id=args.survey_id, misread_tag=args.misread_tag,
                                  gzip=args.gzip, progress=progress, overwrite=args.overwrite,
                                  validation=args.validation,
                                  load_channels=args.load_channels)
    except (ValueError, FileExistsError, NotImplementedError) as exc:
        raise TrackstiffError(f"synth: {exc}") from None
    _say(f"wrote {folder} and {folder.parent / (folder.name + '.truth.json')}")
    return 0


def _published(warehouse: Path, survey_id: str) -> dict:
    """The survey's manifest entry, or one line naming what is published."""
    from pipeline.warehouse import read_manifest

    surveys = read_manifest(warehouse)["surveys"]
    if survey_id not in surveys:
        known = ", ".join(sorted(surveys)[:10]) or "none"
        raise TrackstiffError(f"survey {survey_id!r} is not published in {warehouse} "
                              f"(published: {known})")
    return surveys[survey_id]


def cmd_compare(args: argparse.Namespace) -> int:
    """Re-run the survey (cached steps skip) with the effects asked for, then print the model
    against every measurement: RMSE per channel, the worst 100 m stretches, the history."""
    import json

    from flows.survey import process_survey

    entry = _published(args.warehouse, args.survey_id)
    source = Path(entry["source_dir"])
    if not (source / "survey.toml").exists():
        raise TrackstiffError(f"{source}: the survey's folder is gone (published from there)")
    work_root = args.warehouse.resolve() / "_work" / args.survey_id
    last = work_root / entry["key"][:16] / "invert.json"
    options = json.loads(last.read_text())["options"] if last.exists() else {}
    effects = (_effects(args.effects) if args.effects is not None
               else list(options.get("effects", [])))
    modules = _modules(args.effects_module) or list(options.get("effect_modules", []))
    inversion = args.inversion or options.get("inversion", "winkler")
    _check_options(inversion, effects, modules)
    state = process_survey(str(source), str(args.warehouse), inversion, effects,
                           effect_modules=modules, return_state=True)
    if state.is_failed():
        print(f"trackstiff: {state.message}", file=sys.stderr)
        return _exit_code(state)
    res = state.result()
    cmp = json.loads((work_root / res["key"][:16] / "compare.json").read_text())
    _print_compare(cmp, effects)
    return 0


def _print_compare(cmp: dict, effects: list[str]) -> None:
    import polars as pl

    _say(f"{cmp['model_run_id']}: effects {', '.join(effects) or 'none (baseline)'}")
    if not cmp["rmse_table"]:
        _say("no extra measurements to compare with (no passes/ or validation/ runs)")
        return
    with pl.Config(tbl_rows=60, tbl_hide_dataframe_shape=True, float_precision=3,
                   tbl_width_chars=120, fmt_str_lengths=40):
        _say("RMSE per channel (measured - predicted):")
        print(pl.DataFrame(cmp["rmse_table"]))
        worst = pl.DataFrame(cmp["worst"])
        if worst.height:
            _say("Worst 100 m stretches (RMS of the residual over the channel's RMSE):")
            print(worst.select(pl.exclude("feature_distance_m")))
    for note in cmp["notes"]:
        _say(f"note: {note}")


def cmd_report(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from pipeline.report import STEPS, ReportOptions, build_report, write_report

    if not 30 <= args.dpi <= 600:
        raise TrackstiffError(f"--dpi {args.dpi}: choose 30 to 600")
    if args.worst < 0:
        raise TrackstiffError(f"--worst {args.worst}: must be 0 or more")
    out = args.output or Path(f"report-{args.survey_id}.html")
    if not out.parent.is_dir():  # before the work, not after it
        raise TrackstiffError(f"{out}: folder {out.parent} does not exist")
    options = ReportOptions(n_worst=args.worst, seed_figures=not args.no_seed_figures,
                            dpi=args.dpi)
    with tqdm(total=len(STEPS), desc="report", unit="section", disable=args.quiet) as bar:
        def progress(name: str) -> None:
            bar.set_postfix_str(name)
            bar.update(1)

        text = build_report(args.warehouse, args.survey_id, options=options, progress=progress)
    path = write_report(text, out)
    _say(f"wrote {path} ({len(text) / 1e6:.1f} MB, self-contained: open it in any browser)")
    return 0


def cmd_sql(args: argparse.Namespace) -> int:
    import duckdb

    from pipeline.warehouse import connect_readonly

    con = connect_readonly(args.warehouse)
    try:
        rel = con.sql(args.query)
    except duckdb.Error as exc:
        raise TrackstiffError(f"SQL error: {str(exc).splitlines()[0]}") from None
    if rel is None:
        return 0
    if args.format == "csv":
        rel.pl().write_csv(sys.stdout)
    elif args.format == "json":
        sys.stdout.write(rel.pl().write_json() + "\n")
    else:
        rel.show(max_rows=args.max_rows, max_width=250)
    return 0


def _diagnose_table(summary: dict) -> str:
    """The diagnosis rows as a fixed-width text table (RMSEs in noise-floor units)."""
    head = ("effect", "verdict", "red %", "CI low", "CI high", "before", "after", "params")
    lines = [f"{head[0]:<17} {head[1]:<16} {head[2]:>7} {head[3]:>7} {head[4]:>7} "
             f"{head[5]:>7} {head[6]:>7}  {head[7]}"]

    def num(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}" if abs(v) < 1e4 else f"{v:.3g}"

    for r in summary["rows"]:
        lines.append(f"{r['effect']:<17} {r['verdict']:<16} {num(r['reduction_pct']):>7} "
                     f"{num(r['ci_low_pct']):>7} {num(r['ci_high_pct']):>7} "
                     f"{num(r['heldout_rmse_before']):>7} {num(r['heldout_rmse_after']):>7}  "
                     f"{r['params']}")
        if r.get("note"):
            lines.append(f"{'':<17} {r['note']}")
    return "\n".join(lines)


def cmd_diagnose(args: argparse.Namespace) -> int:
    import json

    from pipeline.chain import ChainOptions, assemble_step, diagnose_step
    from pipeline.warehouse import publish

    warehouse = Path(args.warehouse).resolve()
    entry = _published(warehouse, args.survey_id)
    work = warehouse / "_work" / args.survey_id / entry["key"][:16]
    if not (work / "compare.json").exists():
        raise TrackstiffError(f"{work}: no compare of this survey's model run; re-run it with "
                              "`trackstiff run --force`")
    options = ChainOptions(**json.loads((work / "compare.json").read_text())["options"])
    quiet = args.json or args.quiet
    tried = None
    if args.candidates:
        from pipeline.effects import available

        tried = tuple(_effects(args.candidates))
        unknown = [c for c in tried if c not in available()]
        if unknown:
            raise TrackstiffError(f"--candidates: unknown effect {unknown[0]!r} (available: "
                                  f"{', '.join(available())})")
    summary = diagnose_step(entry["source_dir"], work, options, seed=args.seed,
                            candidates=tried,
                            progress=None if quiet else (lambda m: print(m, file=sys.stderr)))
    staged = assemble_step(entry["source_dir"], work, options)  # with derived/diagnosis
    publish(warehouse, staged["survey_id"], staged["line_id"], staged["tables"],
            key=staged["key"], content_sha256=staged["content_sha256"],
            source_dir=staged["source_dir"])
    if args.json:
        sys.stdout.write(json.dumps(summary["rows"], default=str) + "\n")
        return 0
    _say(f"{args.survey_id} ({summary['model_run_id']}, effects: "
         f"{', '.join(summary['effects']) or 'none'}): {summary['conclusion']}")
    f = summary["folds"]
    _say(f"held out: {f['n_blocks']} blocks of {f['block_m']:.0f} m in {f['n_folds']} folds, "
         f"{f['buffer_m']:.0f} m buffers; RMSE in noise-floor units (1 = at the floor); "
         f"threshold {summary['settings']['threshold_pct']:g} %, Holm over the candidates")
    _say(_diagnose_table(summary))
    _say("noise floor: " + ", ".join(
        f"{n['source'].split('/')[0]} {n['channel']} {n['noise_floor']:.3g} {n['unit']}"
        for n in summary["noise_floor"]))
    for source, sig in summary["unexplained_structure"].items():
        where = ", ".join(f"{w['milepost_start']:.3f}-{w['milepost_end']:.3f}"
                          for w in sig["worst_stretches"][:3])
        corr = ", ".join(f"{k} {v:+.2f}" for k, v in sig["correlation"].items()
                         if v is not None)
        _say(f"unexplained structure in {source}: RMS {sig['rms_noise_units']:.2f} x floor, "
             f"worst at mileposts {where}; spectral peak {sig['peak_wavelength_m'] or 0:.0f} m;"
             f" correlation {corr}")
    _say(f"({summary['evaluations']} model evaluations in {summary['seconds']:.0f} s; rows in "
         f"the diagnosis view of {args.warehouse})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trackstiff", description=__doc__.splitlines()[0])
    parser.add_argument("--verbose", action="store_true",
                        help="show Prefect's log lines and full warnings")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="the main job on the bundled sample surveys")
    _warehouse_arg(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("run", help="ingest, align, invert and publish one survey")
    p.add_argument("survey_dir", type=Path)
    _warehouse_arg(p)
    p.add_argument("--effects", default=None, help="comma-separated effect names")
    p.add_argument("--inversion", choices=("winkler", "cubic"), default="winkler")
    p.add_argument("--force", action="store_true", help="re-run even if unchanged")
    p.add_argument("--effects-module", action="append", metavar="MODULE",
                   help="a .py file or dotted module defining your own effects (repeatable)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("nightly", help="every new or changed survey folder of INBOX")
    p.add_argument("inbox", type=Path)
    _warehouse_arg(p)
    p.add_argument("--effects", default=None)
    p.add_argument("--inversion", choices=("winkler", "cubic"), default="winkler")
    p.set_defaults(func=cmd_nightly)

    p = sub.add_parser("serve", help="nightly over INBOX on a cron schedule (needs a Prefect "
                                     "server: prefect server start, PREFECT_API_URL)")
    p.add_argument("inbox", type=Path)
    _warehouse_arg(p)
    p.add_argument("--cron", default="0 2 * * *", help="cron schedule (default 0 2 * * *)")
    p.add_argument("--timezone", default="UTC", help="IANA time zone of --cron (default UTC)")
    p.add_argument("--name", default=None, help="deployment name (default: INBOX's folder name)")
    p.add_argument("--effects", default=None)
    p.add_argument("--inversion", choices=("winkler", "cubic"), default="winkler")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("synth", help="write a synthetic survey with its truth")
    p.add_argument("out_dir", type=Path)
    p.add_argument("--km", type=float, default=20.0)
    p.add_argument("--hidden", default=None, help="EFFECT[=k=v,...]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise-mm", type=float, default=0.15)
    p.add_argument("--survey-id", default=None)
    p.add_argument("--misread-tag", action="store_true")
    p.add_argument("--gzip", action="store_true")
    p.add_argument("--overwrite", action="store_true", help="replace an existing folder")
    p.add_argument("--validation", action="store_true",
                   help="add an instrumented-car run (500 Hz wheel loads; ~4 s CPU per km)")
    p.add_argument("--load-channels", action="store_true",
                   help="log the measuring wheels' loads (load_left_kN, load_right_kN)")
    p.add_argument("--quiet", action="store_true")
    _warehouse_arg(p)
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("compare", help="the model against every measurement of a survey")
    p.add_argument("survey_id")
    _warehouse_arg(p)
    p.add_argument("--effects", default=None,
                   help="comma-separated effects (default: those of its last publication)")
    p.add_argument("--inversion", choices=("winkler", "cubic"), default=None)
    p.add_argument("--effects-module", action="append", metavar="MODULE",
                   help="a .py file or dotted module defining your own effects (repeatable)")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("report", help="a self-contained HTML report of one published survey")
    p.add_argument("survey_id")
    _warehouse_arg(p)
    p.add_argument("-o", "--output", type=Path, default=None,
                   help="HTML file to write (default report-SURVEY_ID.html)")
    p.add_argument("--worst", type=int, default=3,
                   help="anomalies that get a wheel-load figure (default 3)")
    p.add_argument("--no-seed-figures", action="store_true",
                   help="skip the seed paper's figures (they ride the hopper: a few seconds)")
    p.add_argument("--dpi", type=int, default=110, help="figure resolution (default 110)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("diagnose", help="rank the catalogue effects the survey's model lacks "
                                        "by held-out error reduction")
    p.add_argument("survey_id")
    _warehouse_arg(p)
    p.add_argument("--json", action="store_true", help="print the diagnosis rows as JSON")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.add_argument("--candidates", default=None,
                   help="comma-separated effects to try (default: every one the model lacks)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_diagnose)

    p = sub.add_parser("sql", help="ad hoc read-only SQL on the warehouse")
    p.add_argument("query")
    _warehouse_arg(p)
    p.add_argument("--format", choices=("table", "csv", "json"), default="table")
    p.add_argument("--max-rows", type=int, default=40)
    p.set_defaults(func=cmd_sql)
    return parser


def _quiet() -> None:
    """Prefect's console log lines off (they still reach a Prefect server's API), and each
    Python warning as one line."""
    os.environ.setdefault("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", "CRITICAL")
    warnings.showwarning = lambda message, category, *a, **k: print(
        f"trackstiff: warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    warnings.simplefilter("ignore", ResourceWarning)
    if not getattr(args, "verbose", False) and args.func is not cmd_serve:
        _quiet()
    try:
        return int(args.func(args) or 0)
    except TrackstiffError as exc:
        print(f"trackstiff: {exc}", file=sys.stderr)
        return getattr(exc, "exit_code", EXIT_USER_ERROR)
    except KeyboardInterrupt:
        print("trackstiff: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a read-only or full file system: one line, not a traceback
        problem = system_problem(exc)
        if getattr(args, "verbose", False):
            raise
        if problem is None and "Prefect API server" in str(exc):  # a machine too busy
            problem = TrackstiffError(f"{exc} (retry, or start one: see README, Nightly)")
            problem.exit_code = EXIT_FAILED
        if problem is None:
            raise
        print(f"trackstiff: {problem}", file=sys.stderr)
        return problem.exit_code


if __name__ == "__main__":
    sys.exit(main())
