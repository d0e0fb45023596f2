"""Read water-quality samples from CSV into the shape `water_eval.evaluate_watershed` takes.

Two layouts, both with a header row:

    site,period,pH,COD,TP,NH3N,DO      one row per sample; rows of the same site and period are averaged
    period,pH,COD,TP,NH3N,DO           no site column: every row belongs to one site (the paper's Table 2)

Blank lines and lines starting with `#` are ignored. Header names are case-insensitive and accept the usual
spellings (`NH3-N`, `CODcr`, ...); periods accept `flood`/`wet`/`abundant`, `normal`/`flat`, `dry`, `annual`.
Concentrations are mg/L. Every error names the line it is on.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable
from pathlib import Path

from .water_eval import INDICATORS, PERIODS, WaterEvaluationError

DEFAULT_SITE = 1  # site id of a file without a site column

COLUMN_ALIASES = {
    "site": "site", "site_id": "site", "station": "site",
    "period": "period", "season": "period",
    "ph": "pH",
    "cod": "COD", "codcr": "COD", "cod_cr": "COD",
    "tp": "TP",
    "nh3n": "NH3N", "nh3-n": "NH3N", "nh3_n": "NH3N", "nh₃-n": "NH3N",
    "do": "DO",
}
PERIOD_ALIASES = {
    "annual": "annual", "year": "annual", "yearly": "annual",
    "flood": "flood", "wet": "flood", "abundant": "flood",
    "normal": "normal", "flat": "normal",
    "dry": "dry",
}

Samples = dict[int | str, dict[str, dict[str, float]]]


class WaterCsvError(WaterEvaluationError):
    """A sample file that cannot be read; `line` is the 1-based line number (None for the whole file)."""

    def __init__(self, source: str, line: int | None, message: str):
        self.source, self.line = source, line
        super().__init__(f"{source}:{line}: {message}" if line is not None else f"{source}: {message}")


def _site_id(text: str) -> int | str:
    # Numeric ids stay numbers so that site 6 in a file matches site 6 of a world or a mission.
    return int(text) if text.isdigit() else text


def _header(cells: list[str], source: str, line: int) -> list[str]:
    columns = []
    for cell in cells:
        name = COLUMN_ALIASES.get(cell.strip().lower())
        if name is None:
            raise WaterCsvError(source, line, f"unknown column {cell.strip()!r}; expected "
                                f"site (optional), period, {', '.join(INDICATORS)}")
        if name in columns:
            raise WaterCsvError(source, line, f"column {name} appears twice")
        columns.append(name)
    missing = [c for c in ("period", *INDICATORS) if c not in columns]
    if missing:
        raise WaterCsvError(source, line, f"missing column(s) {', '.join(missing)}")
    return columns


def parse_samples(lines: Iterable[str], source: str = "<csv>") -> Samples:
    """Parse CSV text (an iterable of lines) into {site: {period: {indicator: mean value}}}."""
    columns: list[str] | None = None
    sums: dict[int | str, dict[str, dict[str, float]]] = {}
    counts: dict[tuple[int | str, str], int] = {}
    for number, raw in enumerate(lines, start=1):
        text = raw.strip()
        if not text or text.startswith("#"):
            continue
        cells = [c.strip() for c in next(csv.reader([text]))]
        if columns is None:
            columns = _header(cells, source, number)
            continue
        if len(cells) != len(columns):
            raise WaterCsvError(source, number, f"expected {len(columns)} values ({','.join(columns)}), "
                                f"got {len(cells)}")
        row = dict(zip(columns, cells, strict=True))
        site = _site_id(row["site"]) if "site" in row else DEFAULT_SITE
        if site == "":
            raise WaterCsvError(source, number, "empty site")
        period = PERIOD_ALIASES.get(row["period"].lower())
        if period is None:
            raise WaterCsvError(source, number, f"unknown period {row['period']!r}; expected {', '.join(PERIODS)}")
        values = {}
        for name in INDICATORS:
            cell = row[name]
            try:
                value = float(cell)
            except ValueError:
                raise WaterCsvError(source, number, f"{name} is not a number: {cell!r}") from None
            if not math.isfinite(value) or value < 0:
                raise WaterCsvError(source, number, f"{name} must be a finite, non-negative number, got {cell!r}")
            if name == "pH" and value > 14:
                raise WaterCsvError(source, number, f"pH must lie in 0-14, got {cell!r}")
            values[name] = value
        target = sums.setdefault(site, {}).setdefault(period, dict.fromkeys(INDICATORS, 0.0))
        for name, value in values.items():
            target[name] += value
        counts[(site, period)] = counts.get((site, period), 0) + 1
    if columns is None:
        raise WaterCsvError(source, None, "no header row (expected e.g. site,period,pH,COD,TP,NH3N,DO)")
    if not sums:
        raise WaterCsvError(source, None, "no samples after the header")
    return {site: {period: {k: v / counts[(site, period)] for k, v in totals.items()}
                   for period, totals in periods.items()}
            for site, periods in sums.items()}


def read_samples(path: str | Path) -> Samples:
    """Read a sample file (see the module docstring)."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8-sig") as handle:
            return parse_samples(handle, str(path))
    except OSError as exc:
        raise WaterCsvError(str(path), None, f"cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise WaterCsvError(str(path), None, f"not UTF-8 text: {exc}") from exc
