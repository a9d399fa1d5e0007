"""Both codes over several beds: the comparisons `compare.py` made in OUT directories, one bed each.

    python validation/yade/over_beds.py OUT [OUT ...] [--out table.md]

Each OUT is one `compare.py` call (its own bed: another `run.seed`). Prints, and writes with
--out, the per-bed table and the means over the beds on which both codes finished (± the standard
error from the spread between beds; the realisations table of compare.py), warpfiber's means over
all its beds, and the beds a code has no result for, with the reason its log gives (a YADE drag that
blew up says so, `yade_run.py`). Directories of disks give a disk's columns (F_d, F_l, C_d).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare import CODES, realisations_table, steady  # noqa: E402


def _reason(out: Path, code: str) -> str:
    """The last line of a code's log that says why it stopped, or that it has no result."""
    log = out / f"{code}-0.log"
    lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()] if log.exists() else []
    said = [ln for ln in lines if "blew up" in ln or "Error" in ln]
    return said[-1].strip() if said else "no result"


def collect(dirs: list[Path]) -> tuple[list[tuple], dict, dict]:
    """(runs with both codes as (tag, warpfiber summary, YADE summary), {tag: warpfiber summary}
    of every bed warpfiber finished, {tag: reason} of each bed without YADE's result)."""
    both, wf, missing = [], {}, {}
    for out in dirs:
        tag = out.name
        s = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else None
        if s and s["codes"] == list(CODES):
            both.append((tag, *s["runs"][0][1:]))
            wf[tag] = s["runs"][0][1]
            continue
        if (out / "warpfiber-0.h5").exists():
            wf[tag] = steady(out / "warpfiber-0.h5")
        missing[tag] = _reason(out, "yade")
    return both, wf, missing


def text(dirs: list[Path]) -> str:
    both, wf, missing = collect(dirs)
    lines = [f"Beds with both codes' results: {len(both)} of {len(dirs)}.", ""]
    if both:
        lines.append(realisations_table(both, list(CODES)))
    if wf:
        lines += [f"warpfiber over all its {len(wf)} beds:", "", realisations_table(list(wf.items()), ["warpfiber"])]
    if missing:
        lines += ["No YADE result:", ""] + [f"- {tag}: {why}" for tag, why in missing.items()] + [""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    absent = [str(d) for d in a.dirs if not d.is_dir()]
    if absent:
        print(f"over_beds: not a directory: {', '.join(absent)}", file=sys.stderr)
        return 2
    t = text(a.dirs)
    if a.out:
        a.out.write_text(t)
    print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
