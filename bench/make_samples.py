"""Regenerate data_samples/ with `trackstiff synth` (deterministic; 5 MB at most in all).

* TS-CLEAN     a clean 3 km survey
* TS-CUBIC     the same kind of track with a cubic foundation hidden in it
* TS-PROFILE   with the rail profile hidden in h
* TS-BADROWS   a clean survey with bad rows and a misread tag: processed, rows quarantined
* TS-BROKEN    a truncated gzip log: refused with one line, nothing published
"""

from __future__ import annotations

import gzip
import shutil
import sys
from pathlib import Path

from pipeline.synth import synth_survey

OUT = Path(__file__).resolve().parent.parent / "data_samples"
KM = 3.0


def _rewrite_gz(path: Path, edit) -> None:
    with gzip.open(path, "rt") as fh:
        lines = fh.read().splitlines()
    lines = edit(lines)
    with gzip.open(path, "wt", compresslevel=9) as fh:
        fh.write("\n".join(lines) + "\n")


def main() -> int:
    for p in OUT.glob("TS-*"):
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    OUT.mkdir(exist_ok=True)
    synth_survey(OUT, km=KM, seed=11, survey_id="TS-CLEAN", gzip=True)
    synth_survey(OUT, km=KM, seed=12, survey_id="TS-CUBIC", hidden="cubic_foundation", gzip=True)
    synth_survey(OUT, km=KM, seed=13, survey_id="TS-PROFILE", hidden="rail_profile", gzip=True)
    bad = synth_survey(OUT, km=KM, seed=14, survey_id="TS-BADROWS", gzip=True, misread_tag=True)

    def spoil(lines: list[str]) -> list[str]:
        header = lines[0].split(",")
        h = header.index("h_left_mm")
        row = lines[100].split(",")
        row[h] = "12.3.4"  # not a number
        lines[100] = ",".join(row)
        lines[200] = lines[198]  # time going backwards (a repeated earlier row)
        row = lines[300].split(",")
        row[header.index("speed_mps")] = "-3.0"  # impossible speed
        lines[300] = ",".join(row)
        return lines

    _rewrite_gz(bad / "deflection.csv.gz", spoil)
    broken = synth_survey(OUT, km=KM, seed=15, survey_id="TS-BROKEN", gzip=True)
    data = (broken / "deflection.csv.gz").read_bytes()
    (broken / "deflection.csv.gz").write_bytes(data[: len(data) // 2])  # truncated transfer
    for truth in OUT.glob("TS-*.truth.json"):  # truths are not part of the inbox
        dest = OUT / "truth"
        dest.mkdir(exist_ok=True)
        shutil.move(truth, dest / truth.name)
        toml = OUT / truth.name.removesuffix(".truth.json") / "survey.toml"
        toml.write_text(toml.read_text().replace(f"truth in ../{truth.name}",
                                                 f"truth in ../truth/{truth.name}", 1))
    size = sum(p.stat().st_size for p in OUT.rglob("*") if p.is_file())
    print(f"data_samples: {size / 1e6:.2f} MB")
    return 0 if size <= 5e6 else 1


if __name__ == "__main__":
    sys.exit(main())
