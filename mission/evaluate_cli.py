"""`uavcluster evaluate water FILE.csv [--waterbody river|lake] [--json]`.

Runs the fuzzy comprehensive evaluation of `mission.water_eval` on a file of samples (layouts in
`mission.water_csv`) and prints a table per site and the watershed summary, or with `--json` one JSON
object (`WatershedEvaluation.to_dict()` plus the source file and the period weights). Bad input prints
`error: <file>:<line>: <what is wrong>` on stderr and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TextIO

from . import water_eval as we
from .water_csv import read_samples

EXIT_BAD_INPUT = 2


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("kind", choices=["water"], help="what to evaluate: water (water-quality samples)")
    p.add_argument("file", metavar="FILE.csv", help="samples: site,period,pH,COD,TP,NH3N,DO (site optional)")
    p.add_argument("--waterbody", choices=list(we.WATERBODIES), default="river",
                   help="which GB 3838 TP limits apply (default river)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of tables")


def _table(headers: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return [fmt.format(*headers).rstrip(), fmt.format(*("-" * w for w in widths)).rstrip(),
            *(fmt.format(*r).rstrip() for r in rows)]



def format_report(result: we.WatershedEvaluation, source: str) -> str:
    weights = we.period_weights()
    lines = [f"Water quality: {source} ({len(result.sites)} site(s), {result.waterbody}, "
             f"GB 3838-2002 fuzzy comprehensive evaluation)", ""]
    headers = ["site", "class", "PI", "status", *(f"PI {p}" for p in we.PERIODS),
               *(f"m{name}" for name in we.CLASS_NAMES), "notes"]
    rows = []
    for site, e in result.sites.items():
        notes = []
        if e.annual_derived:
            notes.append("annual = mean of periods")
        bad_ph = [p for p, s in e.periods.items() if not s.ph_compliant and not (p == "annual" and e.annual_derived)]
        if bad_ph:
            notes.append(f"pH outside 6-9 ({', '.join(bad_ph)})")
        if e.grade.max_membership_class != e.water_class:
            notes.append(f"max membership {we.class_name(e.grade.max_membership_class)}")
        rows.append([
            str(site), we.class_label(e.water_class), f"{e.pi:.3f}", we.CLASS_STATUS[e.water_class - 1],
            *(f"{e.periods[p].pi:.3f}" if p in e.periods else "-" for p in we.PERIODS),
            *(f"{m:.2f}" for m in e.grade.composite), "; ".join(notes),
        ])
    lines += _table(headers, rows)
    overall = result.overall
    labels = dict(zip(we.REPORTED_CLASSES, we.CLASS_LABELS, strict=True))
    counts = ", ".join(f"{labels[name]} {n}" for name, n in result.class_counts.items())
    lines += [
        "",
        f"Watershed: class {we.class_label(overall.water_class)} ({we.CLASS_STATUS[overall.water_class - 1]}), "
        f"PI {overall.pi:.3f} from the per-period means over all sites; mean site PI {result.mean_site_pi:.3f}",
        f"Sites per class: {counts}",
        "Mild pollution (PI > 0.4): " + (", ".join(f"site {s} (PI {result.sites[s].pi:.3f})"
                                                   for s in result.mild_pollution_sites) or "none"),
        "Worst sites: " + ", ".join(f"{s} (PI {result.sites[s].pi:.3f})" for s in result.worst_sites),
        "Period weights: " + ", ".join(f"{p} {w:.3f}" for p, w in weights.weights.items())
        + f" (AHP consistency ratio {weights.consistency_ratio:.3f})",
        "PI bands: <= 0.10 I, 0.10-0.25 II, 0.25-0.40 III, 0.40-0.55 IV, > 0.55 V; "
        "劣V: band V with the indicators beyond the class V limits (class position > 5.5)",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    try:
        samples = read_samples(args.file)
        result = we.evaluate_watershed(samples, args.waterbody)
    except we.WaterEvaluationError as exc:
        message = str(exc)
        # Evaluation errors (after parsing) name the site, not a line; say which file they came from.
        print(f"error: {message if message.startswith(str(args.file)) else f'{args.file}: {message}'}", file=err)
        return EXIT_BAD_INPUT
    if args.json:
        document = {"source": str(args.file), "period_weights": we.period_weights().to_dict(), **result.to_dict()}
        print(json.dumps(document), file=out)
    else:
        print(format_report(result, str(args.file)), file=out)
    return 0
