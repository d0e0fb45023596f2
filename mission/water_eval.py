"""Fuzzy comprehensive water-quality evaluation (GB 3838-2002), per sample, per site and per watershed.

Pure: mappings of numbers in, frozen dataclasses out (each with `to_dict()` giving JSON-ready types).
Concentrations are mg/L, pH is unitless. The method follows the paper's section IV.B and DESIGN.md
section 4; where the paper is silent the choices below decide, each for a stated reason.

Class limits
    GB 3838-2002 limits for classes I-V (DESIGN.md section 7). TP has separate river and lake limits
    (`waterbody="river"|"lake"`). COD has the same limit (15 mg/L) for classes I and II.

Membership functions (one per graded indicator: COD, TP, NH3-N, DO)
    A value is first mapped to a continuous *class position* u, piecewise linear in the value, with
    u = k + 0.5 exactly at the class-k limit: a limit is the boundary between class k and k+1, so a value
    on it belongs half to each, and the class with the largest membership of a single indicator is its
    GB 3838 single-factor class. The cores (u = k) are the middles of the class intervals. Below the
    class I interval the anchor is "clean water": 0 mg/L for COD, TP and NH3-N (u = 0.5), and 9.0 mg/L
    for DO (its class I interval mirrored from class II, 7.5 + 1.5, close to saturation at 20 degC).
    DO is reversed (more is better) by evaluating it on the negated axis. Memberships are triangles
    on u: r_k = max(0, 1 - |u - k|) with u clipped to [1, 5], which gives trapezoids for I and V, makes
    every membership vector sum to 1, and moves membership only from a class to the next worse one as
    the value worsens. Where two limits coincide (COD I = II = 15) u jumps from 1.5 to 2.5 just above
    the limit: 15 mg/L still meets class I, 15.1 mg/L fails class II as well.

pH
    GB 3838 sets 6-9 for every class, so inside that band pH cannot tell the classes apart; weighting
    it would only pull every site towards class I. It is therefore a pass/fail gate, not a graded
    indicator: inside 6-9 its membership is class I and its weight 0. A sample with pH outside 6-9 meets
    no class at all, so its composite membership is class V outright (the worst class on this scale).

Indicator weights
    Fixed, equal weights (0.25) for COD, TP, NH3-N and DO, overridable with `indicator_weights`.
    Exceedance-ratio weights (w_i ~ c_i / s_i, recomputed per sample) were rejected: they make the result
    non-monotone. Raising a clean indicator's concentration inside its class-I plateau raises its weight
    and pulls the composite towards its clean membership, so a worse sample can score better.

Period weights
    An AHP judgment matrix over (annual, flood, normal, dry): the annual mean matters most, then the
    lowest-flow period (dry: the least water dilutes pollutants most weakly), then flood and normal
    (DEFAULT_PERIOD_JUDGMENT). Weights are the normalised principal eigenvector; the consistency ratio
    CR = ((lambda_max - n) / (n - 1)) / RI must be below 0.1 (Saaty's random index RI). A site missing
    some periods uses the weights of the periods it has, renormalised; a missing annual mean is the mean
    of the periods given.

Composite and PI
    Site composite membership b = sum_j beta_j sum_i w_i r_i(c_ij) over periods j and indicators i (the
    paper's PI sum with the weighted-average operator). Its *level* h = sum_k k b_k in [1, 5] is the mean
    class. PI is the composite membership dotted with class scores on the paper's scale,
    CLASS_SCORES = (0.025, 0.175, 0.325, 0.475, 0.625), i.e. PI = 0.025 + 0.15 (h - 1). The scores are
    spaced so that the paper's bands fall exactly half-way between adjacent classes:

        PI <= 0.10 class I, 0.10-0.25 class II (paper), 0.25-0.40 class III, 0.40-0.55 class IV, > 0.55 V

    and PI > 0.40 ("mild pollution" in the paper) means the composite leans to class IV or worse, the
    class Chinese surface-water reports call mild pollution. PI saturates at 0.625 (all class V): the
    membership scale does not grade water beyond class V; the class below does.

Worse than class V (劣V)
    Chinese water reports give water beyond the class V limits a sixth class, 劣V ("worse_than_V",
    class number 6, "severe pollution"). Memberships stop at class V, so the sixth class is read off
    the unclipped class positions instead: the *class position* of an evaluation is the weighted mean
    of its indicators' positions u (u = 5.5 is exactly the class V limit, beyond it u grows with the
    last interval's slope), averaged over periods with the period weights like the composite. Water
    is 劣V when its PI is in the class V band and its class position is beyond 5.5: on the weighted
    average its indicators exceed the class V limits. A sample with pH outside 6-9 meets no class
    and is 劣V (its position counts as at least 6). Both conditions only grow as an indicator worsens,
    so the class stays monotone. The single-factor class of one indicator beyond its class V limit
    is 劣V too (6).

Class
    `water_class` is the PI band (or 劣V, above). `max_membership_class` is the class with the largest composite
    membership (ties go to the worse class) and is reported alongside. The headline uses the band because
    maximum membership is not monotone on ordered classes: b = (0.42, 0.58, 0, 0, 0) is class II, and
    worsening one indicator so that 0.2 of class II moves to class III gives (0.42, 0.38, 0.2, 0, 0),
    class I. The two agree whenever the membership lies on two adjacent classes (always so for a single
    indicator) except on an exact tie; they can differ when it is spread wider, e.g. (0.14, 0.30, 0.51, 0.05, 0)
    has most membership in III but a PI of 0.245 (class II).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

INDICATORS = ("pH", "COD", "TP", "NH3N", "DO")
GRADED_INDICATORS = ("COD", "TP", "NH3N", "DO")
PERIODS = ("annual", "flood", "normal", "dry")
SAMPLED_PERIODS = ("flood", "normal", "dry")
WATERBODIES = ("river", "lake")
CLASS_NAMES = ("I", "II", "III", "IV", "V")  # the classes memberships are over
N_CLASSES = len(CLASS_NAMES)
WORSE_THAN_V = N_CLASSES + 1  # class number of water beyond the class V limits
WORSE_THAN_V_NAME, WORSE_THAN_V_LABEL = "worse_than_V", "劣V"
REPORTED_CLASSES = (*CLASS_NAMES, WORSE_THAN_V_NAME)  # what `class` can be, in class-number order
CLASS_LABELS = (*CLASS_NAMES, WORSE_THAN_V_LABEL)  # as Chinese water reports write them
CLASS_STATUS = ("excellent", "good", "fair", "mild pollution", "moderate pollution", "severe pollution")
CLASS_V_LIMIT_POSITION = N_CLASSES + 0.5  # class position of a value exactly on its class V limit

# GB 3838-2002 limits for classes I..V, mg/L. DO is a minimum, the others are maxima.
CLASS_LIMITS: dict[str, tuple[float, ...]] = {
    "COD": (15.0, 15.0, 20.0, 30.0, 40.0),
    "NH3N": (0.15, 0.5, 1.0, 1.5, 2.0),
    "DO": (7.5, 6.0, 5.0, 3.0, 2.0),
}
TP_LIMITS: dict[str, tuple[float, ...]] = {
    "river": (0.02, 0.1, 0.2, 0.3, 0.4),
    "lake": (0.01, 0.025, 0.05, 0.1, 0.2),
}
HIGHER_IS_BETTER = frozenset({"DO"})
# Value of "clean water" below the class I interval (u = 0.5); see the module docstring.
CLEAN_ANCHOR: dict[str, float] = {"COD": 0.0, "TP": 0.0, "NH3N": 0.0, "DO": 9.0}
PH_RANGE = (6.0, 9.0)
PH_PHYSICAL_RANGE = (0.0, 14.0)

DEFAULT_INDICATOR_WEIGHTS: dict[str, float] = {name: 0.25 for name in GRADED_INDICATORS}

# Saaty-scale judgments, rows/columns in PERIODS order: annual is 8x as important as flood and normal and
# 7x as important as dry; dry is 2x as important as flood and normal; flood and normal are equal.
DEFAULT_PERIOD_JUDGMENT: tuple[tuple[float, ...], ...] = (
    (1.0, 8.0, 8.0, 7.0),
    (1 / 8, 1.0, 1.0, 1 / 2),
    (1 / 8, 1.0, 1.0, 1 / 2),
    (1 / 7, 2.0, 2.0, 1.0),
)
# Saaty's random consistency index by matrix order.
RANDOM_INDEX = {1: 0.0, 2: 0.0, 3: 0.58, 4: 0.90, 5: 1.12, 6: 1.24, 7: 1.32, 8: 1.41, 9: 1.45}
MAX_CONSISTENCY_RATIO = 0.1

PI_CLASS_STEP = 0.15
CLASS_SCORES = tuple(0.025 + PI_CLASS_STEP * k for k in range(N_CLASSES))  # 0.025, 0.175, ..., 0.625
PI_BAND_UPPER = (0.10, 0.25, 0.40, 0.55)  # upper edges of classes I..IV on the PI scale
MILD_POLLUTION_PI = 0.40

# The paper's Table 2 lists COD ~0.09 under "mg/L" next to a normal range of "< 15". Read as g/L that
# would be ~90 mg/L, far beyond class V and contrary to the paper's "COD reached normal levels", so it is
# not g/L; we read it as a normalised value c/s against the class I-II limit of 15 mg/L (~1.4 mg/L).
# Either reading (0.09 or 1.4 mg/L) is far inside class I, so the evaluation does not depend on it.
PAPER_TABLE2_COD_REFERENCE_MG_L = CLASS_LIMITS["COD"][1]


class WaterEvaluationError(ValueError):
    """Input that cannot be evaluated: unknown or missing indicator or period, bad value or weights."""


def paper_table2_cod_to_mg_per_l(normalised_cod: float) -> float:
    """The paper's Table 2 COD (a fraction of the 15 mg/L class I-II limit) in mg/L."""
    return float(normalised_cod) * PAPER_TABLE2_COD_REFERENCE_MG_L


def class_name(class_number: int) -> str:
    """"I".."V", or "worse_than_V" for class 6."""
    return REPORTED_CLASSES[class_number - 1]


def class_label(class_number: int) -> str:
    """"I".."V", or "劣V" for class 6, as a Chinese water report writes it."""
    return CLASS_LABELS[class_number - 1]


# -- single indicators -----------------------------------------------------------------------------------
def _check_waterbody(waterbody: str) -> None:
    if waterbody not in WATERBODIES:
        raise WaterEvaluationError(f"unknown waterbody {waterbody!r}; expected one of {', '.join(WATERBODIES)}")


def _check_value(indicator: str, value: Any) -> float:
    if indicator not in INDICATORS:
        raise WaterEvaluationError(f"unknown indicator {indicator!r}; expected one of {', '.join(INDICATORS)}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise WaterEvaluationError(f"{indicator} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise WaterEvaluationError(f"{indicator} must be finite, got {number}")
    if number < 0:
        raise WaterEvaluationError(f"{indicator} cannot be negative, got {number}")
    if indicator == "pH" and not PH_PHYSICAL_RANGE[0] <= number <= PH_PHYSICAL_RANGE[1]:
        raise WaterEvaluationError(f"pH must lie in 0-14, got {number}")
    return number


def class_limits(indicator: str, waterbody: str = "river") -> tuple[float, ...]:
    """GB 3838-2002 limits of classes I..V for a graded indicator, mg/L."""
    _check_waterbody(waterbody)
    if indicator == "TP":
        return TP_LIMITS[waterbody]
    if indicator in CLASS_LIMITS:
        return CLASS_LIMITS[indicator]
    raise WaterEvaluationError(f"{indicator!r} has no class limits; graded indicators: {', '.join(GRADED_INDICATORS)}")


def class_position(indicator: str, value: float, waterbody: str = "river") -> float:
    """Continuous class coordinate u of one value: k + 0.5 at the class-k limit, 0.5 at clean water.

    Values beyond the class V limit continue with the last interval's slope (u > 5.5)."""
    value = _check_value(indicator, value)
    limits = class_limits(indicator, waterbody)
    # Evaluate on a "worse is larger" axis so that DO (a minimum) uses the same code.
    sign = -1.0 if indicator in HIGHER_IS_BETTER else 1.0
    anchors = [sign * CLEAN_ANCHOR[indicator]] + [sign * s for s in limits]
    x = sign * value
    if x <= anchors[0]:
        return 0.5
    if x > anchors[-1]:
        return N_CLASSES + 0.5 + (x - anchors[-1]) / (anchors[-1] - anchors[-2])
    # First limit the value meets; with coinciding limits (COD I = II) the stricter class wins.
    upper = int(np.searchsorted(np.asarray(anchors[1:]), x, side="left")) + 1
    lower = upper - 1
    return lower + 0.5 + (x - anchors[lower]) / (anchors[upper] - anchors[lower])


def _triangles(position: float) -> np.ndarray:
    u = min(max(position, 1.0), float(N_CLASSES))
    classes = np.arange(1, N_CLASSES + 1, dtype=float)
    return np.maximum(0.0, 1.0 - np.abs(u - classes))


def ph_compliant(ph: float) -> bool:
    return PH_RANGE[0] <= ph <= PH_RANGE[1]


def memberships(indicator: str, value: float, waterbody: str = "river") -> np.ndarray:
    """Membership of one value in classes I..V (5 numbers in [0, 1] summing to 1)."""
    value = _check_value(indicator, value)
    _check_waterbody(waterbody)
    if indicator == "pH":
        return np.eye(N_CLASSES)[0 if ph_compliant(value) else N_CLASSES - 1]
    return _triangles(class_position(indicator, value, waterbody))


def single_factor_class(indicator: str, value: float, waterbody: str = "river") -> int:
    """GB 3838 class of one value by its limits alone: 1..5, or 6 (WORSE_THAN_V) beyond class V."""
    value = _check_value(indicator, value)
    if indicator == "pH":
        return 1 if ph_compliant(value) else WORSE_THAN_V
    for k, limit in enumerate(class_limits(indicator, waterbody), start=1):
        if (value >= limit) if indicator in HIGHER_IS_BETTER else (value <= limit):
            return k
    return WORSE_THAN_V


# -- weights -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PeriodWeights:
    weights: dict[str, float]
    consistency_ratio: float
    lambda_max: float
    consistency_index: float
    judgment: tuple[tuple[float, ...], ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "weights": {p: round(w, 4) for p, w in self.weights.items()},
            "consistency_ratio": round(self.consistency_ratio, 4),
            "lambda_max": round(self.lambda_max, 4),
            "consistency_index": round(self.consistency_index, 4),
            "judgment": [[round(a, 4) for a in row] for row in self.judgment],
        }


def period_weights(judgment: Any = None) -> PeriodWeights:
    """AHP weights of (annual, flood, normal, dry) from a reciprocal judgment matrix in PERIODS order.

    Raises WaterEvaluationError for a matrix that is not 4x4, positive and reciprocal, or whose
    consistency ratio is not below 0.1 (such judgments contradict each other and must be revised)."""
    matrix = np.asarray(DEFAULT_PERIOD_JUDGMENT if judgment is None else judgment, dtype=float)
    n = len(PERIODS)
    if matrix.shape != (n, n):
        raise WaterEvaluationError(f"period judgment matrix must be {n}x{n} ({', '.join(PERIODS)}), "
                                   f"got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)) or np.any(matrix <= 0):
        raise WaterEvaluationError("period judgment matrix entries must be finite and positive")
    if not np.allclose(matrix * matrix.T, 1.0, rtol=1e-6):
        raise WaterEvaluationError("period judgment matrix must be reciprocal: a[j][i] = 1 / a[i][j], diagonal 1")
    eigenvalues, eigenvectors = np.linalg.eig(matrix)
    principal = int(np.argmax(eigenvalues.real))
    lambda_max = float(eigenvalues[principal].real)
    vector = np.abs(eigenvectors[:, principal].real)
    vector /= vector.sum()
    consistency_index = max(0.0, (lambda_max - n) / (n - 1))
    consistency_ratio = consistency_index / RANDOM_INDEX[n]
    if consistency_ratio >= MAX_CONSISTENCY_RATIO:
        raise WaterEvaluationError(f"period judgment matrix is inconsistent: consistency ratio "
                                   f"{consistency_ratio:.3f} must be below {MAX_CONSISTENCY_RATIO}")
    return PeriodWeights(
        weights={p: float(w) for p, w in zip(PERIODS, vector, strict=True)},
        consistency_ratio=float(consistency_ratio),
        lambda_max=lambda_max,
        consistency_index=float(consistency_index),
        judgment=tuple(tuple(float(a) for a in row) for row in matrix),
    )


def normalised_indicator_weights(indicator_weights: Mapping[str, float] | None = None) -> dict[str, float]:
    """Weights of the graded indicators, summing to 1 (missing ones weigh 0)."""
    given = DEFAULT_INDICATOR_WEIGHTS if indicator_weights is None else indicator_weights
    for name, weight in given.items():
        if name == "pH":
            raise WaterEvaluationError("pH is a pass/fail gate (6-9 for every class) and takes no weight")
        if name not in GRADED_INDICATORS:
            raise WaterEvaluationError(f"unknown indicator {name!r} in weights; "
                                       f"expected some of {', '.join(GRADED_INDICATORS)}")
        if not math.isfinite(float(weight)) or float(weight) < 0:
            raise WaterEvaluationError(f"weight of {name} must be finite and non-negative, got {weight!r}")
    total = sum(float(given.get(name, 0.0)) for name in GRADED_INDICATORS)
    if total <= 0:
        raise WaterEvaluationError("indicator weights must not all be zero")
    return {name: float(given.get(name, 0.0)) / total for name in GRADED_INDICATORS}


# -- composite -------------------------------------------------------------------------------------------
def level_of(composite: np.ndarray) -> float:
    """Mean class sum_k k b_k of a membership vector (1 = all class I, 5 = all class V)."""
    return float(np.dot(np.arange(1, N_CLASSES + 1), composite))


def pi_of(composite: np.ndarray) -> float:
    """Composite index on the paper's scale: membership dotted with CLASS_SCORES."""
    return float(np.dot(CLASS_SCORES, composite))


def class_of_pi(pi: float) -> int:
    """Class 1..5 of a PI by the bands; a PI on a band edge belongs to the better class."""
    for k, upper in enumerate(PI_BAND_UPPER, start=1):
        if pi <= upper + 1e-12:
            return k
    return N_CLASSES


def _max_membership_class(composite: np.ndarray) -> int:
    best = float(composite.max())
    # Ties (within rounding) go to the worse class: the cautious reading.
    return int(np.flatnonzero(composite >= best - 1e-12)[-1]) + 1


def _rounded(vector: np.ndarray | tuple[float, ...], digits: int = 4) -> list[float]:
    return [round(float(v), digits) for v in vector]


def water_class_of(pi: float, position: float) -> int:
    """The PI band's class, or WORSE_THAN_V for a class V PI whose class position is beyond the class V
    limit (see the module docstring)."""
    band = class_of_pi(pi)
    return WORSE_THAN_V if band == N_CLASSES and position > CLASS_V_LIMIT_POSITION + 1e-12 else band


@dataclass(frozen=True)
class Grade:
    """What every evaluated thing reports: composite membership, level, PI, class position and the classes."""

    composite: tuple[float, ...]
    level: float
    pi: float
    water_class: int
    max_membership_class: int
    position: float  # weighted mean class position, unclipped (5.5: on the class V limit)

    @classmethod
    def of(cls, composite: np.ndarray, position: float | None = None) -> Grade:
        """position None: the composite's level (at most 5, so never 劣V: memberships alone cannot tell)."""
        pi = pi_of(composite)
        position = level_of(composite) if position is None else position
        return cls(tuple(float(v) for v in composite), level_of(composite), pi, water_class_of(pi, position),
                   _max_membership_class(composite), float(position))

    @property
    def mild_pollution(self) -> bool:
        return self.pi > MILD_POLLUTION_PI + 1e-12

    def to_dict(self) -> dict[str, Any]:
        return {
            "class": class_name(self.water_class),
            "class_label": class_label(self.water_class),
            "class_number": self.water_class,
            "status": CLASS_STATUS[self.water_class - 1],
            "pi": round(self.pi, 3),
            "level": round(self.level, 3),
            "class_position": round(self.position, 3),
            "mild_pollution": self.mild_pollution,
            "max_membership_class": class_name(self.max_membership_class),
            "max_membership_class_number": self.max_membership_class,
            "memberships": dict(zip(CLASS_NAMES, _rounded(self.composite), strict=True)),
        }


# -- samples ---------------------------------------------------------------------------------------------
class _Graded:
    """pi, water_class and mild_pollution of an evaluation, read off its grade."""

    grade: Grade

    @property
    def pi(self) -> float:
        return self.grade.pi

    @property
    def water_class(self) -> int:
        return self.grade.water_class

    @property
    def mild_pollution(self) -> bool:
        return self.grade.mild_pollution


@dataclass(frozen=True)
class SampleEvaluation(_Graded):
    values: dict[str, float]
    waterbody: str
    memberships: dict[str, tuple[float, ...]]  # per indicator, classes I..V
    single_factor_classes: dict[str, int]  # GB 3838 class of each indicator alone (6 = worse than V)
    indicator_weights: dict[str, float]
    ph_compliant: bool
    grade: Grade

    def to_dict(self) -> dict[str, Any]:
        return {
            **self.grade.to_dict(),
            "waterbody": self.waterbody,
            "ph_compliant": self.ph_compliant,
            "values": {k: round(v, 4) for k, v in self.values.items()},
            "indicator_memberships": {k: dict(zip(CLASS_NAMES, _rounded(v), strict=True))
                                      for k, v in self.memberships.items()},
            "single_factor_classes": {k: class_name(c) for k, c in self.single_factor_classes.items()},
            "indicator_weights": {k: round(v, 4) for k, v in self.indicator_weights.items()},
        }


def _check_sample(values: Mapping[str, Any]) -> dict[str, float]:
    if not isinstance(values, Mapping):
        raise WaterEvaluationError(f"a sample must map indicator names to numbers, got {type(values).__name__}")
    unknown = [k for k in values if k not in INDICATORS]
    if unknown:
        raise WaterEvaluationError(f"unknown indicator(s) {', '.join(map(repr, unknown))}; "
                                   f"expected {', '.join(INDICATORS)}")
    missing = [k for k in INDICATORS if k not in values]
    if missing:
        raise WaterEvaluationError(f"missing indicator(s) {', '.join(missing)}; a sample needs {', '.join(INDICATORS)}")
    return {k: _check_value(k, values[k]) for k in INDICATORS}


def evaluate_sample(values: Mapping[str, float], waterbody: str = "river", *,
                    indicator_weights: Mapping[str, float] | None = None) -> SampleEvaluation:
    """Evaluate one set of indicator values (one period's mean at one site)."""
    checked = _check_sample(values)
    _check_waterbody(waterbody)
    weights = normalised_indicator_weights(indicator_weights)
    per_indicator = {k: memberships(k, v, waterbody) for k, v in checked.items()}
    compliant = ph_compliant(checked["pH"])
    position = sum(weights[k] * class_position(k, checked[k], waterbody) for k in GRADED_INDICATORS)
    if compliant:
        composite = sum(weights[k] * per_indicator[k] for k in GRADED_INDICATORS)
    else:  # pH outside 6-9 meets no class at all: 劣V
        composite = np.eye(N_CLASSES)[N_CLASSES - 1]
        position = max(position, float(WORSE_THAN_V))
    return SampleEvaluation(
        values=checked,
        waterbody=waterbody,
        memberships={k: tuple(float(x) for x in v) for k, v in per_indicator.items()},
        single_factor_classes={k: single_factor_class(k, v, waterbody) for k, v in checked.items()},
        indicator_weights=weights,
        ph_compliant=compliant,
        grade=Grade.of(np.asarray(composite, dtype=float), position),
    )


# -- sites -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SiteEvaluation(_Graded):
    site: int | str | None
    waterbody: str
    periods: dict[str, SampleEvaluation]
    period_weights: dict[str, float]  # renormalised over the periods present
    consistency_ratio: float
    annual_derived: bool  # the annual mean was computed from the other periods
    grade: Grade

    def to_dict(self) -> dict[str, Any]:
        return {
            "site": self.site,
            **self.grade.to_dict(),
            "waterbody": self.waterbody,
            "period_weights": {p: round(w, 4) for p, w in self.period_weights.items()},
            "consistency_ratio": round(self.consistency_ratio, 4),
            "annual_derived": self.annual_derived,
            "periods": {p: e.to_dict() for p, e in self.periods.items()},
        }


def evaluate_site(periods: Mapping[str, Mapping[str, float]], waterbody: str = "river", *,
                  site: int | str | None = None, judgment: Any = None,
                  indicator_weights: Mapping[str, float] | None = None) -> SiteEvaluation:
    """Evaluate one site from its period means (some of annual, flood, normal, dry).

    Without an annual mean, the annual mean is the mean of the given periods; the period weights are those
    of the periods present, renormalised."""
    label = "" if site is None else f"site {site}: "
    if not isinstance(periods, Mapping) or not periods:
        raise WaterEvaluationError(f"{label}no periods given; expected some of {', '.join(PERIODS)}")
    unknown = [p for p in periods if p not in PERIODS]
    if unknown:
        raise WaterEvaluationError(f"{label}unknown period(s) {', '.join(map(repr, unknown))}; "
                                   f"expected {', '.join(PERIODS)}")
    try:
        checked = {p: _check_sample(v) for p, v in periods.items()}
    except WaterEvaluationError as exc:
        raise WaterEvaluationError(f"{label}{exc}") from None
    annual_derived = "annual" not in checked
    if annual_derived:
        checked["annual"] = {k: float(np.mean([v[k] for v in checked.values()])) for k in INDICATORS}
    ahp = period_weights(judgment)
    present = [p for p in PERIODS if p in checked]
    total = sum(ahp.weights[p] for p in present)
    weights = {p: ahp.weights[p] / total for p in present}
    samples = {p: evaluate_sample(checked[p], waterbody, indicator_weights=indicator_weights) for p in present}
    composite = sum(weights[p] * np.asarray(samples[p].grade.composite) for p in present)
    position = sum(weights[p] * samples[p].grade.position for p in present)
    return SiteEvaluation(site, waterbody, samples, weights, ahp.consistency_ratio, annual_derived,
                          Grade.of(np.asarray(composite, dtype=float), position))


# -- watersheds ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WatershedEvaluation:
    waterbody: str
    sites: dict[int | str, SiteEvaluation]
    class_counts: dict[str, int]  # sites per class, by water_class
    mild_pollution_sites: list[int | str]  # PI > 0.4, worst first
    worst_sites: list[int | str]  # up to three, worst first
    mean_site_pi: float
    overall: SiteEvaluation  # evaluation of the per-period means over all sites (the paper's Table 2)

    def to_dict(self) -> dict[str, Any]:
        return {
            "waterbody": self.waterbody,
            "site_count": len(self.sites),
            "overall": {k: v for k, v in self.overall.to_dict().items() if k != "site"},
            "mean_site_pi": round(self.mean_site_pi, 3),
            "class_counts": dict(self.class_counts),
            "mild_pollution_sites": list(self.mild_pollution_sites),
            "worst_sites": list(self.worst_sites),
            "sites": [s.to_dict() for s in self.sites.values()],
        }


WORST_SITES_SHOWN = 3


def evaluate_watershed(sites: Mapping[int | str, Mapping[str, Mapping[str, float]]], waterbody: str = "river", *,
                       judgment: Any = None,
                       indicator_weights: Mapping[str, float] | None = None) -> WatershedEvaluation:
    """Evaluate every site, count the classes, rank the worst, and evaluate the watershed means."""
    if not isinstance(sites, Mapping) or not sites:
        raise WaterEvaluationError("a watershed needs at least one site")
    evaluated = {sid: evaluate_site(periods, waterbody, site=sid, judgment=judgment,
                                    indicator_weights=indicator_weights)
                 for sid, periods in sites.items()}
    counts = {name: 0 for name in REPORTED_CLASSES}
    for e in evaluated.values():
        counts[class_name(e.water_class)] += 1
    ranked = sorted(evaluated, key=lambda sid: evaluated[sid].pi, reverse=True)
    # The paper's Table 2: each period's indicator means over the sites that sampled it (annual included
    # only where every site gave one, else derived per site like the rest).
    means: dict[str, dict[str, float]] = {}
    for period in SAMPLED_PERIODS:
        rows = [p[period] for p in sites.values() if period in p]
        if rows:
            means[period] = {k: float(np.mean([float(r[k]) for r in rows])) for k in INDICATORS}
    if all("annual" in p for p in sites.values()):
        means["annual"] = {k: float(np.mean([float(p["annual"][k]) for p in sites.values()])) for k in INDICATORS}
    elif means:
        means["annual"] = {k: float(np.mean([e.periods["annual"].values[k] for e in evaluated.values()]))
                           for k in INDICATORS}
    overall = evaluate_site(means, waterbody, site="watershed", judgment=judgment,
                            indicator_weights=indicator_weights)
    return WatershedEvaluation(
        waterbody=waterbody,
        sites=evaluated,
        class_counts=counts,
        mild_pollution_sites=[sid for sid in ranked if evaluated[sid].mild_pollution],
        worst_sites=ranked[:WORST_SITES_SHOWN],
        mean_site_pi=float(np.mean([e.pi for e in evaluated.values()])),
        overall=overall,
    )


__all__ = [
    "CLASS_LABELS", "CLASS_LIMITS", "CLASS_NAMES", "CLASS_SCORES", "DEFAULT_INDICATOR_WEIGHTS",
    "DEFAULT_PERIOD_JUDGMENT", "GRADED_INDICATORS", "INDICATORS", "MILD_POLLUTION_PI", "PERIODS", "PI_BAND_UPPER",
    "REPORTED_CLASSES", "TP_LIMITS", "WORSE_THAN_V",
    "Grade", "PeriodWeights", "SampleEvaluation", "SiteEvaluation", "WaterEvaluationError", "WatershedEvaluation",
    "class_label", "class_limits", "class_of_pi", "class_position", "evaluate_sample", "evaluate_site",
    "evaluate_watershed", "memberships", "paper_table2_cod_to_mg_per_l", "period_weights", "single_factor_class",
    "water_class_of",
]
