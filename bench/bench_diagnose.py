"""Benchmark of ``trackstiff diagnose``: the confusion matrix over hidden effects and clean
seeds, the error staircase, and timings. Prints Markdown (date, machine).

    .venv/bin/python bench/bench_diagnose.py [--km 4] [--out /tmp/bench_diagnose]
        [--only cubic_foundation,void] [--clean 10] [--timing-km 12] [--no-matrix]
        [--fake-voids 10] [--timing-hidden friction_wedge,void,rail_profile]

Each case: a synthetic survey (``pipeline.synth``, validation run and extra pass, seeded
parameters spread over their ranges), the chain (ingest, align, invert, track, compare), then
``chain.diagnose_step``. Targets (docs/lab.md): each hidden effect named ``missing`` and first in
>= 17 of 18 cases; once added, the held-out RMSE of the channels it touches falls >= 50 % or to
within 1.25x the measured noise floor; at most one ``missing`` over the 10 clean seeds; 12 km
diagnosed in <= 120 s. Slow (tens of minutes): not in CI.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import re
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from _machine import cpu_name  # noqa: E402  (bench/_machine.py)

from pipeline import chain  # noqa: E402
from pipeline.synth import synth_survey  # noqa: E402

# hidden effect -> three parameter sets over its range (synth names), and survey options
CASES: dict[str, list[dict]] = {
    "rail_profile": [{}, {}, {}],
    "dynamic_load": [{}, {}, {}],
    "cubic_foundation": [{"y_c": 3.0}, {"y_c": 5.0}, {"y_c": 8.0}],
    "void": [{"g": 0.8}, {"g": 1.5}, {"g": 3.0}],
    # the synth's default draw (c_t0 = the car's 6e4 N s/m, n 0.5-1.5) moves the 25 Hz wheel
    # loads by 0.01-0.03 kN RMS, far under their 0.6 kN noise floor: no measurement here can
    # see it. These cover the upper half of c_t0's range instead (docs/lab.md).
    "track_damping": [{"c_t0": 1.5e5, "n": 0.5}, {"c_t0": 3e5, "n": 1.0},
                      {"c_t0": 6e5, "n": 1.5}],
    "friction_wedge": [{"mu_w": 0.05, "c_s": 0.0}, {"mu_w": 0.10, "c_s": 6e3},
                       {"mu_w": 0.15, "c_s": 1.2e4}],
}
LOAD_CHANNELS = {"dynamic_load", "rail_profile", None}  # the main run logs its loads (a ride each)
# the channels each effect changes: with load channels on, rail_profile and dynamic_load move
# the main run's loads (and the stiffness every ride uses) as well as the passes' h
TOUCHES = {"rail_profile": ("h", "Q"), "dynamic_load": ("h", "Q"), "cubic_foundation": ("h", "Q"),
           "void": ("h", "Q"), "track_damping": ("Q",), "friction_wedge": ("Q",)}


def machine() -> str:
    cpu = cpu_name()
    return f"{platform.node()}, {os.cpu_count()} cores, {cpu}, Python {platform.python_version()}"


# survey.toml's [trackstiff.void] table: its header and every line up to the next header
VOID_SECTION = re.compile(r"\n\[trackstiff\.void\]\n(?:(?!\[)[^\n]*(?:\n|$))*")


def void_intervals_to_toml(root: Path, truth: dict) -> None:
    """Give the survey its void intervals (the stretches a user suspects of hanging ties):
    ``[trackstiff.void] intervals`` from the truth, gaps left to the fit."""
    iv = truth["hidden_effect"]["params"].get("intervals") or []
    rows = [[round(f["milepost_start"], 6), round(f["milepost_end"], 6)] for f in iv]
    text = (root / "survey.toml").read_text()
    text = VOID_SECTION.sub("", text)
    text += "\n[trackstiff.void]\nintervals = " + json.dumps(rows) + "\n"
    (root / "survey.toml").write_text(text)


def run_case(out: Path, hidden: str | None, params: dict, seed: int, km: float,
             reuse: bool = False) -> dict:
    t0 = time.perf_counter()
    root = out / "in" / f"SYN-{seed}-{hidden or 'clean'}"
    work = out / "work" / root.name
    again = reuse and (work / "compare.json").exists()
    if not again:
        root = synth_survey(out / "in", km=km, seed=seed, hidden=hidden,
                            hidden_params=params or None, validation=True,
                            survey_id=root.name,  # the bench's names say what is hidden
                            load_channels=hidden in LOAD_CHANNELS, overwrite=True)
        truth = json.loads((out / "in" / f"{root.name}.truth.json").read_text())
        if hidden == "void":
            void_intervals_to_toml(root, truth)
    t_synth = time.perf_counter() - t0
    t1 = time.perf_counter()
    opts = chain.ChainOptions()
    if not again:  # the surveys and their compares of an earlier run (the model runs of
        shutil.rmtree(work, ignore_errors=True)  # the diagnosis are cached there too)
        chain.ingest_step(root, work)
        chain.align_step(root, work)
        chain.invert_step(root, work, opts)
        chain.simulate_prepare_step(root, work, opts)
        chain.compare_step(root, work, opts)
    t_chain = time.perf_counter() - t1
    t2 = time.perf_counter()
    s = chain.diagnose_step(root, work, opts)
    t_diag = time.perf_counter() - t2
    missing = [m.split(":")[0] for m in s["missing"]]
    row = next((r for r in s["rows"] if r["effect"] == hidden), None)
    floors = {u: float(np.mean([n["noise_floor"] for n in s["noise_floor"] if n["unit"] == u]))
              for u in ("mm", "kN")}
    falls = error_falls(hidden, row, floors)
    return {"hidden": hidden, "params": params, "seed": seed, "missing": missing,
            "first": missing[0] if missing else None, "row": row, "falls": falls,
            "floors": floors, "t_synth": t_synth, "t_chain": t_chain, "t_diag": t_diag,
            "evaluations": s["evaluations"], "structure": list(s["unexplained_structure"]),
            "verdicts": {r["effect"]: r["verdict"] for r in s["rows"]}}


def error_falls(hidden: str | None, row: dict | None, floors: dict) -> bool | None:
    """The issue's second target for a found effect: the held-out RMSE of every channel kind
    it touches (TOUCHES) falls by half or to within 1.25x the measured floor (mm, kN)."""
    if not (hidden and row and row["verdict"] == "missing"):
        return None
    ok = []
    for kind in TOUCHES[hidden]:
        unit = "mm" if kind == "h" else "kN"
        b = row[f"heldout_rmse_before_{kind}_{unit}"]
        a = row[f"heldout_rmse_after_{kind}_{unit}"]
        if b is not None:
            ok.append(a <= 0.5 * b or a <= 1.25 * floors[unit])
    return all(ok) if ok else None


def _fmt(v, nd=2) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def report(results: list[dict], timing: list[dict], km: float) -> str:
    lines = [f"# bench_diagnose ({dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC)", "",
             f"Machine: {machine()}", "", f"Surveys of {km:g} km, validation run and extra pass "
             "each (load channels on for clean, rail_profile and dynamic_load).", ""]
    effects = list(CASES)
    lines += ["## Confusion (rows: hidden; columns: first effect called missing)", "",
              "| hidden \\ first | " + " | ".join(effects) + " | none | first correct | "
              "error falls |", "|---" * (len(effects) + 4) + "|"]
    total_ok = 0
    for hidden in [*effects, None]:
        rs = [r for r in results if r["hidden"] == hidden]
        if not rs:
            continue
        counts = [sum(r["first"] == e for r in rs) for e in effects]
        none = sum(r["first"] is None for r in rs)
        ok = sum(r["first"] == hidden for r in rs) if hidden else none
        total_ok += ok if hidden else 0
        falls = sum(bool(error_falls(r["hidden"], r["row"], r["floors"])) for r in rs)
        lines.append(f"| {hidden or 'clean'} | " + " | ".join(map(str, counts))
                     + f" | {none} | {ok}/{len(rs)} | {falls if hidden else '-'} |")
    n_hidden = sum(r["hidden"] is not None for r in results)
    n_clean_missing = sum(len(r["missing"]) for r in results if r["hidden"] is None)
    lines += ["", f"Hidden named missing and first: {total_ok}/{n_hidden}; `missing` calls over "
              f"the clean seeds: {n_clean_missing}.", "",
              "## Cases", "",
              "| hidden | params | seed | missing (order) | reduction % | CI low % | "
              "h before/after mm | Q before/after kN | floor h mm / Q kN | evals | diagnose s |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        row = r["row"] or {}
        lines.append(
            f"| {r['hidden'] or 'clean'} | {json.dumps(r['params'])} | {r['seed']} | "
            f"{', '.join(r['missing']) or '-'} | {_fmt(row.get('reduction_pct'), 1)} | "
            f"{_fmt(row.get('ci_low_pct'), 1)} | "
            f"{_fmt(row.get('heldout_rmse_before_h_mm'), 3)}/"
            f"{_fmt(row.get('heldout_rmse_after_h_mm'), 3)} | "
            f"{_fmt(row.get('heldout_rmse_before_Q_kN'))}/{_fmt(row.get('heldout_rmse_after_Q_kN'))}"
            f" | {_fmt(r['floors']['mm'], 3)} / {_fmt(r['floors']['kN'])} | {r['evaluations']} | "
            f"{r['t_diag']:.0f} |")
    if timing:
        lines += ["", "## Timing", "", "| survey | chain s | diagnose s (every model run new) | "
                  "diagnose s (again, cached) | evaluations | missing |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {t['km']:g} km {t.get('hidden') or 'clean'}, validation, "
                  f"{'load channels' if t.get('load_channels', True) else 'no load channels'} | "
                  f"{t['t_chain']:.0f} | {t['t_diag']:.0f} | {t['t_again']:.1f} | "
                  f"{t['evaluations']} | {', '.join(t.get('missing', [])) or '-'} |"
                  for t in timing]
    return "\n".join(lines)


def timing_case(out: Path, km: float, hidden: str | None = None) -> dict:
    """Diagnose on a ``km`` survey (clean, or ``hidden`` at the synth's default draw), every
    model run new, then again with them cached (s). Load channels as in the matrix."""
    load_channels = hidden in LOAD_CHANNELS
    root = synth_survey(out / "in", km=km, seed=999, hidden=hidden, validation=True,
                        load_channels=load_channels, overwrite=True)
    if hidden == "void":
        void_intervals_to_toml(root, json.loads((out / "in" / f"{root.name}.truth.json")
                                                .read_text()))
    work = out / "work" / root.name
    shutil.rmtree(work, ignore_errors=True)
    opts = chain.ChainOptions()
    t = time.perf_counter()
    chain.ingest_step(root, work)
    chain.align_step(root, work)
    chain.invert_step(root, work, opts)
    chain.simulate_prepare_step(root, work, opts)
    chain.compare_step(root, work, opts)
    t_chain = time.perf_counter() - t
    t = time.perf_counter()
    s = chain.diagnose_step(root, work, opts)
    t_diag = time.perf_counter() - t
    t = time.perf_counter()
    chain.diagnose_step(root, work, opts)  # every model evaluation is reused from work/
    return {"km": km, "hidden": hidden, "load_channels": load_channels, "t_chain": t_chain,
            "t_diag": t_diag, "t_again": time.perf_counter() - t,
            "evaluations": s["evaluations"], "missing": list(s["missing"])}


def fake_void_case(out: Path, seed: int, km: float) -> dict:
    """The void test on clean track: clean survey ``seed`` (made as in the matrix) given 2-4
    fake intervals of 2-8 m at random (drawn like the synth's), diagnosed with the void
    candidate only. A ``missing`` here is a false call."""
    import polars as pl

    from pipeline.survey import M_PER_MI

    name = f"SYN-{seed}-clean"
    root, work = out / "in_fake" / name, out / "work_fake" / name
    if not (work / "compare.json").exists():
        src = out / "in" / name  # the matrix's clean survey, made again only if missing
        if not src.exists():
            src = synth_survey(out / "in", km=km, seed=seed, validation=True,
                               load_channels=True, survey_id=name)
        shutil.rmtree(root, ignore_errors=True)
        shutil.rmtree(work, ignore_errors=True)
        shutil.copytree(src, root)
        opts = chain.ChainOptions()
        chain.ingest_step(root, work)
        chain.align_step(root, work)
        chain.invert_step(root, work, opts)
        chain.simulate_prepare_step(root, work, opts)
        chain.compare_step(root, work, opts)
    mp = pl.read_parquet(work / "derived" / "residuals.parquet")["milepost"]
    lo, hi = float(mp.min()) + 100 / M_PER_MI, float(mp.max()) - 100 / M_PER_MI
    rng = np.random.default_rng(1000 + seed)
    rows = []
    for _ in range(int(rng.integers(2, 5))):
        length = rng.uniform(2.0, 8.0) / M_PER_MI
        a = rng.uniform(lo, hi)
        rows.append([round(a, 6), round(a + length, 6)])
    text = VOID_SECTION.sub("", (root / "survey.toml").read_text())
    (root / "survey.toml").write_text(text + "\n[trackstiff.void]\nintervals = "
                                      + json.dumps(rows) + "\n")
    s = chain.diagnose_step(root, work, chain.ChainOptions(), candidates=("void",))
    r = s["rows"][0]
    return {"seed": seed, "n_intervals": len(rows), "verdict": r["verdict"], "spec": r["spec"],
            "reduction_pct": r.get("reduction_pct"), "ci_low_pct": r.get("ci_low_pct"),
            "p_value": r.get("p_value")}


def naive_verdicts(work: Path, threshold_pct: float = 2.0) -> dict:
    """The naive diagnosis, from the model runs a diagnosis left in ``work/diagnose/``: each
    candidate's best in-sample reduction (%) of the combined RMSE (noise-floor units, every
    compared row, ``pipeline.lab.diagnose.standardise``) over the single-effect fits tried
    for it, called ``missing`` above the same practical threshold; no held-out blocks, no
    interval, no correction for the many fits and candidates. Returns ``{"reductions":
    {effect: %}, "missing": [effects, largest first]}``."""
    import polars as pl

    from pipeline.lab.diagnose import channel_floors, combined_rmse, standardise

    keys = ["source", "channel", "rail", "milepost"]
    base = pl.read_parquet(work / "derived" / "residuals.parquet",
                           columns=[*keys, "unit", "residual"])
    inv, v = standardise(base, channel_floors(base))
    before = combined_rmse(base["residual"].to_numpy() * inv, v)
    best: dict[str, float] = {}
    for done in (work / "diagnose").glob("*/diagnose_eval.json"):
        effects = json.loads(done.read_text())["options"]["effects"]
        if len(effects) != 1:
            continue  # a later step's run: the naive method stops at the first
        run = pl.read_parquet(done.parent / "derived" / "residuals.parquet",
                              columns=[*keys, "residual"])
        r = base.select(keys).join(run, on=keys, how="left", maintain_order="left")
        z = r["residual"].fill_null(np.nan).to_numpy() * inv
        ok = np.isfinite(z)
        pct = 100.0 * (1.0 - combined_rmse(np.where(ok, z, 0.0), np.where(ok, v, 0.0))
                       / before)
        name = effects[0].split(":")[0]
        best[name] = max(best.get(name, -np.inf), pct)
    missing = sorted((e for e, p in best.items() if p > threshold_pct), key=lambda e: -best[e])
    return {"reductions": best, "missing": missing}


def _tally(called: list[list[str]], hidden: str | None) -> tuple[str, int]:
    """("first correct/cases", effects called other than the hidden one) over cases."""
    first = (sum(bool(m) and m[0] == hidden for m in called) if hidden
             else sum(not m for m in called))
    return f"{first}/{len(called)}", sum(len([e for e in m if e != hidden]) for m in called)


def naive_report(out: Path) -> str:
    """The naive confusion over every bench survey of ``out/work`` (SYN-<seed>-<hidden>),
    beside the diagnosis's own verdicts from the same files."""
    rows = []
    for work in sorted((out / "work").glob("SYN-*")):
        seed, hidden = work.name.split("-", 2)[1:]
        if seed == "999" or not (work / "diagnosis.json").exists():
            continue  # the timing survey
        real = json.loads((work / "diagnosis.json").read_text())["missing"]
        rows.append((None if hidden == "clean" else hidden, naive_verdicts(work),
                     [m.split(":")[0] for m in real]))
    lines = ["## The naive diagnosis (in-sample, best fit, no interval) beside ours", "",
             "| hidden | cases | naive: first correct | naive: other effects called | "
             "ours: first correct | ours: other effects called |", "|---|---|---|---|---|---|"]
    for hidden in [*CASES, None]:
        rs = [r for r in rows if r[0] == hidden]
        if not rs:
            continue
        nf, no = _tally([r[1]["missing"] for r in rs], hidden)
        of, oo = _tally([r[2] for r in rs], hidden)
        lines.append(f"| {hidden or 'clean'} | {len(rs)} | {nf} | {no} | {of} | {oo} |")
    return "\n".join(lines)


def limit_memory(gib: float) -> None:
    """Cap this process's data segment: a model run at extreme parameters (tiny stable steps)
    then fails with MemoryError, which the diagnosis reports for that candidate, instead of
    the kernel's OOM killer ending the whole bench."""
    import resource

    cap = int(gib * 2**30)
    resource.setrlimit(resource.RLIMIT_DATA, (cap, cap))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--km", type=float, default=4.0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_diagnose"))
    ap.add_argument("--only", default=None, help="comma-separated hidden effects (and 'clean')")
    ap.add_argument("--clean", type=int, default=10, help="clean seeds")
    ap.add_argument("--per", type=int, default=3, help="cases per hidden effect (at most 3)")
    ap.add_argument("--timing-km", type=float, default=12.0, help="0: skip the timing case")
    ap.add_argument("--timing-hidden", default="",
                    help="comma-separated hidden effects timed too (after the clean one)")
    ap.add_argument("--no-matrix", action="store_true", help="timing cases only")
    ap.add_argument("--results", type=Path, default=None, help="JSON lines of every case")
    ap.add_argument("--naive", action="store_true",
                    help="print the naive diagnosis's confusion over the surveys in --out")
    ap.add_argument("--report-only", action="store_true",
                    help="print the report of the cases already in the results file")
    ap.add_argument("--max-gib", type=float, default=12.0, help="memory cap (GiB)")
    ap.add_argument("--reuse", action="store_true",
                    help="keep the surveys and compares already in --out (diagnose again)")
    ap.add_argument("--fake-voids", type=int, default=0,
                    help="clean seeds 200.. given fake void intervals (the void test's false "
                         "calls); 0: skip")
    args = ap.parse_args()
    limit_memory(args.max_gib)
    only = set(args.only.split(",")) if args.only else None
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    log = args.results or out / "results.jsonl"
    timing_log = out / "timing.json"
    if args.naive:
        print(naive_report(out))
        return
    if args.report_only:
        results = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        timing = json.loads(timing_log.read_text()) if timing_log.exists() else []
        print(report(results, [timing] if isinstance(timing, dict) else timing, args.km))
        return
    timing = []
    if args.timing_km > 0:  # first, while the machine is least busy with this bench
        for hidden in [None, *filter(None, args.timing_hidden.split(","))]:
            timing.append(timing_case(out, args.timing_km, hidden))
            timing_log.write_text(json.dumps(timing))
            print(f"timing: {timing[-1]}", file=sys.stderr, flush=True)
    results = []
    if not args.no_matrix:
        names = [h for h in CASES if only is None or h in only]
        todo = [(h, CASES[h][j], 100 + 10 * list(CASES).index(h) + j)
                for j in range(args.per) for h in names]  # one of each effect, then again
        if only is None or "clean" in only:
            todo += [(None, {}, 200 + k) for k in range(args.clean)]
        for hidden, params, seed in todo:
            r = run_case(out, hidden, params, seed, args.km, args.reuse)
            results.append(r)
            with open(log, "a") as fh:
                fh.write(json.dumps(r, default=str) + "\n")
            print(f"{hidden or 'clean'} {params} seed {seed}: missing {r['missing']} "
                  f"({r['t_diag']:.0f} s diagnose)", file=sys.stderr, flush=True)
    print(report(results, timing, args.km))
    if args.fake_voids:
        fake = [fake_void_case(out, 200 + k, args.km) for k in range(args.fake_voids)]
        print("\n## The void test on clean track (fake intervals)\n\n| seed | intervals | "
              "verdict | fitted | reduction % | CI low % | p |\n|---|---|---|---|---|---|---|")
        for f in fake:
            print(f"| {f['seed']} | {f['n_intervals']} | {f['verdict']} | {f['spec']} | "
                  f"{_fmt(f['reduction_pct'])} | {_fmt(f['ci_low_pct'])} | "
                  f"{_fmt(f['p_value'], 3)} |")
        print(f"\n`missing` calls: {sum(f['verdict'] == 'missing' for f in fake)} of "
              f"{len(fake)}.")


if __name__ == "__main__":
    main()
