"""Registration of validation runs against the synth truth, over a bench_diagnose output folder.

    .venv/bin/python bench/bench_register.py [--out /tmp/bench_diagnose]

For every survey ``SYN-*`` in ``--out/work`` whose compare registered its validation run
(``derived/registration/<run_id>.json``), the validation car's position error against the
truth's odometer law (``pipeline.synth.score.position_error_m``, which the pipeline does not
use), at the used windows' centres: by its tags alone (the naive placement, what a compare
without registration uses) and registered (tags plus the registration's correction). Prints
Markdown: one row per survey, then the range over the registered ones. Reads the files of an
earlier ``bench_diagnose.py`` run; makes nothing.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from _machine import cpu_name  # noqa: E402  (bench/_machine.py)

from pipeline.lab.register import Registration  # noqa: E402
from pipeline.steps.align import run_fit, run_reference  # noqa: E402
from pipeline.steps.workdir import read_validated  # noqa: E402
from pipeline.survey import open_survey  # noqa: E402
from pipeline.synth.score import position_error_m  # noqa: E402


def position_errors(root: Path, work: Path) -> dict | None:
    """Errors (m) of the validation car's axle-1 position, by tags and registered, at the
    registration's used window centres; None when the run was not registered."""
    folder = open_survey(root)
    run = folder.validation[0]
    path = work / "derived" / "registration" / f"{run.run_id}.json"
    if not path.exists():
        return None
    reg = Registration.load(path)
    truth = json.loads(root.with_name(root.name + ".truth.json").read_text())
    reference = run_reference(folder, work)
    prefix, sign, _, fit = run_fit(folder, work, run, reference)
    odo = read_validated(work, f"{prefix}/wheel_loads")["odometer_m"].to_numpy()
    s0 = json.loads((work / "derived" / "track" / "meta.json").read_text())["s0_m"]
    mapping = truth["mapping"]["validation"]
    x = sign * (fit.s_of_odometer(odo) - s0)  # the model's chainage by tags
    by_tags = position_error_m(mapping, odo, fit.s_of_odometer(odo))  # milepost-wise
    g = reg.good
    out = {"survey": root.name, "windows": int(g.size), "used": int(g.sum()),
           "slips_m": [round(s["step_m"], 3) for s in mapping.get("slips", [])]}
    if not g.any():
        return out
    tags_err = sign * np.interp(reg.centre_m[g], x, by_tags)  # along the chainage
    left = tags_err + reg.lag_m[g]
    out |= {"tags_rms_m": float(np.sqrt(np.mean(tags_err ** 2))),
            "tags_max_m": float(np.abs(tags_err).max()),
            "reg_rms_m": float(np.sqrt(np.mean(left ** 2))),
            "reg_max_m": float(np.abs(left).max()),
            "reg_median_m": float(np.median(np.abs(left)))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_diagnose"))
    args = ap.parse_args()
    rows = []
    for work in sorted((args.out / "work").glob("SYN-*")):
        root = args.out / "in" / work.name
        if root.exists() and (work / "compare.json").exists():
            r = position_errors(root, work)
            if r is not None:
                rows.append(r)
    print(f"# bench_register ({dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC, {cpu_name()})\n")
    print("| survey | validation slips m | windows used | by tags RMS / max m | "
          "registered RMS / median / max m |\n|---|---|---|---|---|")
    fmt = "{:.3f}".format
    for r in rows:
        reg = (f"{fmt(r['tags_rms_m'])} / {fmt(r['tags_max_m'])} | {fmt(r['reg_rms_m'])} / "
               f"{fmt(r['reg_median_m'])} / {fmt(r['reg_max_m'])}" if "reg_rms_m" in r
               else "- | not registered")
        print(f"| {r['survey']} | {r['slips_m']} | {r['used']}/{r['windows']} | {reg} |")
    done = [r for r in rows if "reg_rms_m" in r]
    if done:
        def span(k: str) -> str:
            v = [r[k] for r in done]
            return f"{min(v):.3f}-{max(v):.3f}"
        print(f"\nRegistered runs: {len(done)} of {len(rows)}; position error RMS by tags "
              f"{span('tags_rms_m')} m (max {span('tags_max_m')}), registered "
              f"{span('reg_rms_m')} m (max {span('reg_max_m')}).")


if __name__ == "__main__":
    main()
