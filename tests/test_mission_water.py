"""Water-quality fuzzy evaluation (mission.water_eval), its CSV reader and the `evaluate water` command."""

from __future__ import annotations

import argparse
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission import evaluate_cli
from mission import water_eval as we
from mission.water_csv import WaterCsvError, parse_samples, read_samples

ROOT = Path(__file__).resolve().parents[1]
TABLE2 = ROOT / "bench" / "data" / "paper_table2_water_quality.csv"
DEMO_WORLD = ROOT / "autopilot_sim" / "worlds" / "demo.json"

VALUE_RANGES = {"pH": (0.0, 14.0), "COD": (0.0, 80.0), "TP": (0.0, 1.0), "NH3N": (0.0, 4.0), "DO": (0.0, 14.0)}
CLEAN = {"pH": 7.2, "COD": 12.0, "TP": 0.08, "NH3N": 0.3, "DO": 6.5}


def finite(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


# A sample with pH inside 6-9 (pH is a gate, see test_ph_outside_six_to_nine_fails_every_class).
samples = st.fixed_dictionaries({
    "pH": finite(6.0, 9.0),
    **{k: finite(*VALUE_RANGES[k]) for k in we.GRADED_INDICATORS},
})


def worsened(values: dict[str, float], indicator: str, step: float) -> dict[str, float]:
    """The same sample with one indicator made worse by `step` (relative to its class V limit)."""
    scale = we.class_limits(indicator)[-1]
    out = dict(values)
    if indicator == "DO":
        out[indicator] = max(0.0, values[indicator] - step * scale)
    else:
        out[indicator] = values[indicator] + step * scale
    return out


# -- the paper's Table 2 -----------------------------------------------------------------------------------
def test_table2_means_evaluate_to_class_two_with_pi_in_the_paper_band():
    (site,) = read_samples(TABLE2).values()
    result = we.evaluate_site(site)
    assert not result.annual_derived
    assert result.water_class == 2 and result.grade.max_membership_class == 2
    assert 0.10 <= result.pi <= 0.25
    d = result.to_dict()
    assert d["class"] == "II" and d["class_number"] == 2 and d["mild_pollution"] is False
    assert math.isclose(sum(d["memberships"].values()), 1.0, abs_tol=1e-3)
    assert max(d["memberships"], key=d["memberships"].get) == "II"


def test_table2_cod_reading_does_not_change_the_result():
    # Table 2's COD (~0.09) read as mg/L or as a fraction of the 15 mg/L limit: both far inside class I.
    (site,) = read_samples(TABLE2).values()
    rescaled = {p: {**v, "COD": we.paper_table2_cod_to_mg_per_l(v["COD"])} for p, v in site.items()}
    assert 1.0 < rescaled["annual"]["COD"] < 2.0
    a, b = we.evaluate_site(site), we.evaluate_site(rescaled)
    assert a.pi == pytest.approx(b.pi) and a.water_class == b.water_class


# -- period weights ------------------------------------------------------------------------------------------
def test_period_weights_are_consistent_and_rank_annual_then_dry():
    pw = we.period_weights()
    w = pw.weights
    assert set(w) == set(we.PERIODS) and sum(w.values()) == pytest.approx(1.0)
    assert 0 <= pw.consistency_ratio < 0.1
    assert w["annual"] > w["dry"] > max(w["flood"], w["normal"])
    # The weights are the principal eigenvector of the judgment matrix.
    a = np.array(pw.judgment)
    vector = np.array([w[p] for p in we.PERIODS])
    assert np.allclose(a @ vector, pw.lambda_max * vector, rtol=1e-9)
    assert pw.consistency_ratio == pytest.approx((pw.lambda_max - 4) / 3 / 0.90)


def test_a_perfectly_consistent_judgment_has_zero_consistency_ratio():
    ratios = np.array([6.0, 1.0, 1.0, 2.0])
    pw = we.period_weights(ratios[:, None] / ratios[None, :])
    assert pw.consistency_ratio == pytest.approx(0.0, abs=1e-9)
    assert pw.weights["annual"] == pytest.approx(0.6)


@pytest.mark.parametrize("judgment, message", [
    ([[1, 9, 1 / 9, 9], [1 / 9, 1, 9, 1 / 9], [9, 1 / 9, 1, 9], [1 / 9, 9, 1 / 9, 1]], "inconsistent"),
    ([[1, 2, 2, 2], [2, 1, 1, 1], [0.5, 1, 1, 1], [0.5, 1, 1, 1]], "reciprocal"),
    ([[1, 2], [0.5, 1]], "4x4"),
    ([[1, 0, 1, 1], [1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 1]], "positive"),
])
def test_bad_judgment_matrices_are_refused(judgment, message):
    with pytest.raises(we.WaterEvaluationError, match=message):
        we.period_weights(judgment)


# -- memberships ---------------------------------------------------------------------------------------------
@settings(max_examples=300, deadline=None)
@given(indicator=st.sampled_from(we.INDICATORS), fraction=finite(0.0, 1.0),
       waterbody=st.sampled_from(we.WATERBODIES))
def test_memberships_lie_in_zero_one_and_sum_to_one(indicator, fraction, waterbody):
    lo, hi = VALUE_RANGES[indicator]
    r = we.memberships(indicator, lo + fraction * (hi - lo), waterbody)
    assert r.shape == (5,)
    assert np.all(r >= 0) and np.all(r <= 1)
    assert r.sum() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("waterbody", we.WATERBODIES)
@pytest.mark.parametrize("indicator", ["TP", "NH3N", "DO"])
def test_a_value_on_a_class_limit_is_half_in_each_neighbouring_class(indicator, waterbody):
    for k, limit in enumerate(we.class_limits(indicator, waterbody)[:4], start=1):
        r = we.memberships(indicator, limit, waterbody)
        assert r[k - 1] == pytest.approx(0.5) and r[k] == pytest.approx(0.5)


@settings(max_examples=300, deadline=None)
@given(indicator=st.sampled_from(we.GRADED_INDICATORS), fraction=finite(0.0, 1.0),
       waterbody=st.sampled_from(we.WATERBODIES))
def test_largest_membership_of_one_indicator_is_its_gb3838_class(indicator, fraction, waterbody):
    lo, hi = VALUE_RANGES[indicator]
    value = lo + fraction * (hi - lo)
    limits = we.class_limits(indicator, waterbody)
    if any(math.isclose(value, s, rel_tol=1e-9) for s in limits):
        return  # on a limit it is an exact tie between two classes
    r = we.memberships(indicator, value, waterbody)
    assert int(np.argmax(r)) + 1 == min(we.single_factor_class(indicator, value, waterbody), 5)


def test_more_dissolved_oxygen_is_better_and_lake_tp_limits_are_stricter():
    assert we.memberships("DO", 8.5)[0] == 1.0 and we.memberships("DO", 1.0)[4] == 1.0
    assert we.single_factor_class("TP", 0.08, "river") == 2 and we.single_factor_class("TP", 0.08, "lake") == 4
    assert we.single_factor_class("COD", 15.0) == 1 and we.single_factor_class("COD", 15.5) == 3
    assert we.single_factor_class("NH3N", 2.5) == 6


# -- monotonicity --------------------------------------------------------------------------------------------
@settings(max_examples=400, deadline=None)
@given(values=samples, indicator=st.sampled_from(we.GRADED_INDICATORS), step=finite(1e-4, 0.5),
       waterbody=st.sampled_from(we.WATERBODIES))
def test_worsening_one_indicator_never_improves_the_class_or_lowers_pi(values, indicator, step, waterbody):
    before = we.evaluate_sample(values, waterbody)
    after = we.evaluate_sample(worsened(values, indicator, step), waterbody)
    assert after.pi >= before.pi - 1e-12
    assert after.water_class >= before.water_class


@settings(max_examples=150, deadline=None)
@given(periods=st.fixed_dictionaries({p: samples for p in we.SAMPLED_PERIODS}),
       period=st.sampled_from(we.SAMPLED_PERIODS), indicator=st.sampled_from(we.GRADED_INDICATORS),
       step=finite(1e-4, 0.5))
def test_worsening_one_period_never_improves_the_site(periods, period, indicator, step):
    before = we.evaluate_site(periods)
    after = we.evaluate_site({**periods, period: worsened(periods[period], indicator, step)})
    assert after.pi >= before.pi - 1e-12
    assert after.water_class >= before.water_class


def test_maximum_membership_alone_is_not_monotone_which_is_why_the_class_is_the_pi_band():
    # Raising NH3-N moves membership from class II to III and leaves class I the largest.
    before = we.evaluate_sample({"pH": 7.0, "COD": 14.0, "TP": 0.057, "NH3N": 0.60, "DO": 8.6})
    after = we.evaluate_sample({"pH": 7.0, "COD": 14.0, "TP": 0.057, "NH3N": 0.66, "DO": 8.6})
    assert after.grade.max_membership_class < before.grade.max_membership_class
    assert after.water_class >= before.water_class and after.pi > before.pi


def test_ph_outside_six_to_nine_fails_every_class():
    for ph in (5.9, 9.1):
        e = we.evaluate_sample({**CLEAN, "pH": ph})
        # meets no class at all: 劣V, as GB 3838 reports water that fails the class V limits
        assert not e.ph_compliant and e.water_class == we.WORSE_THAN_V and e.mild_pollution
    for ph in (6.0, 9.0):
        assert we.evaluate_sample({**CLEAN, "pH": ph}).ph_compliant
    # Inside 6-9 pH carries no class information and no weight.
    assert we.evaluate_sample({**CLEAN, "pH": 6.2}).pi == we.evaluate_sample({**CLEAN, "pH": 8.8}).pi


# Beyond every class V limit (COD 40, TP 0.4, NH3-N 2.0, DO 2.0 mg/L): Chinese reports class it 劣V.
BEYOND_V = {"pH": 7.0, "COD": 55.0, "TP": 0.6, "NH3N": 3.0, "DO": 1.2}


def test_a_sample_beyond_the_class_v_limits_is_worse_than_v():
    e = we.evaluate_sample(BEYOND_V)
    assert e.water_class == we.WORSE_THAN_V == 6 and e.grade.position > 5.5
    assert set(e.single_factor_classes.values()) == {1, 6}  # pH meets class I, every graded indicator 劣V
    d = e.to_dict()
    assert (d["class"], d["class_label"], d["class_number"], d["status"]) == ("worse_than_V", "劣V", 6,
                                                                               "severe pollution")
    assert d["single_factor_classes"]["COD"] == "worse_than_V"
    # On the class V limits exactly the water is still class V.
    on_limits = we.evaluate_sample({"pH": 7.0, "COD": 40.0, "TP": 0.4, "NH3N": 2.0, "DO": 2.0})
    assert on_limits.water_class == 5 and on_limits.grade.position == pytest.approx(5.5)
    # three indicators beyond V and DO clean: beyond the limits on average, but the PI is band IV
    assert we.evaluate_sample({**BEYOND_V, "DO": 8.0}).water_class == 4


def test_a_site_and_a_watershed_report_worse_than_v_as_their_own_class():
    ws = we.evaluate_watershed({1: {"dry": BEYOND_V, "normal": BEYOND_V}, 2: {"dry": CLEAN}})
    assert ws.sites[1].water_class == we.WORSE_THAN_V and ws.sites[2].water_class < 5
    assert ws.class_counts["worse_than_V"] == 1 and ws.class_counts["V"] == 0
    assert list(ws.class_counts) == ["I", "II", "III", "IV", "V", "worse_than_V"]
    assert ws.to_dict()["sites"][0]["class_label"] == "劣V"


def test_cli_reports_worse_than_v_with_its_label(tmp_path):
    path = tmp_path / "beyond.csv"
    path.write_text("site,period,pH,COD,TP,NH3N,DO\n1,dry,7,55,0.6,3,1.2\n2,dry,7.2,12,0.08,0.3,6.5\n")
    code, out, _ = run_cli("water", str(path))
    assert code == 0
    row = next(line for line in out.splitlines() if line.startswith("1 "))
    assert row.split()[1] == "劣V" and "severe pollution" in row
    assert "Sites per class: I 0, II 1, III 0, IV 0, V 0, 劣V 1" in out


def test_pi_bands_follow_the_paper_scale():
    pis = (0.05, 0.10, 0.11, 0.25, 0.3, 0.4, 0.41, 0.55, 0.6)
    assert [we.class_of_pi(x) for x in pis] == [1, 1, 2, 2, 3, 3, 4, 4, 5]
    pure = [we.Grade.of(np.eye(5)[k]) for k in range(5)]
    assert [g.water_class for g in pure] == [1, 2, 3, 4, 5]
    assert [g.max_membership_class for g in pure] == [1, 2, 3, 4, 5]


# -- sites and watersheds ------------------------------------------------------------------------------------
def test_missing_annual_is_the_mean_of_the_periods_and_weights_are_renormalised():
    periods = {"flood": {**CLEAN, "TP": 0.18}, "dry": {**CLEAN, "TP": 0.06}}
    e = we.evaluate_site(periods)
    assert e.annual_derived and e.periods["annual"].values["TP"] == pytest.approx(0.12)
    assert set(e.period_weights) == {"annual", "flood", "dry"}
    assert sum(e.period_weights.values()) == pytest.approx(1.0)
    full = we.period_weights().weights
    assert e.period_weights["annual"] / e.period_weights["dry"] == pytest.approx(full["annual"] / full["dry"])
    composite = sum(e.period_weights[p] * np.array(e.periods[p].grade.composite) for p in e.period_weights)
    assert e.pi == pytest.approx(we.pi_of(composite))


def demo_sites() -> list[dict]:
    return json.loads(DEMO_WORLD.read_text())["water_sites"]


def test_demo_world_sites_six_and_twelve_are_mildly_polluted_and_the_rest_are_not():
    sites = demo_sites()
    assert sorted(s["id"] for s in sites) == list(range(1, 21))
    result = we.evaluate_watershed({s["id"]: s["periods"] for s in sites})
    for sid, e in result.sites.items():
        if sid in (6, 12):
            assert e.pi > 0.4 and e.mild_pollution
        else:
            assert e.pi < 0.4 and e.water_class in (2, 3)
    assert sorted(result.mild_pollution_sites) == [6, 12]
    assert set(result.worst_sites[:2]) == {6, 12}
    # A mission samples one period; each period alone must tell the same story.
    for s in sites:
        for period, values in s["periods"].items():
            assert (we.evaluate_site({period: values}).pi > 0.4) == (s["id"] in (6, 12)), (s["id"], period)


def test_demo_world_sites_are_spread_along_the_river_clear_of_obstacles():
    world = json.loads(DEMO_WORLD.read_text())
    sites = world["water_sites"]
    for s in sites:
        assert math.hypot(s["north_m"], s["east_m"]) <= 600
        assert set(s["periods"]) == {"flood", "normal", "dry"}
        for o in world["obstacles"]:
            assert math.hypot(s["north_m"] - o["north_m"], s["east_m"] - o["east_m"]) - o["radius_m"] > 30
    for i, a in enumerate(sites):
        for b in sites[i + 1:]:
            assert math.hypot(a["north_m"] - b["north_m"], a["east_m"] - b["east_m"]) >= 25


def test_watershed_summary_adds_up():
    sites = {s["id"]: s["periods"] for s in demo_sites()}
    result = we.evaluate_watershed(sites)
    assert sum(result.class_counts.values()) == len(sites) == 20
    for name, count in result.class_counts.items():
        assert count == sum(1 for e in result.sites.values() if we.class_name(e.water_class) == name)
    pis = [result.sites[s].pi for s in result.worst_sites]
    assert pis == sorted(pis, reverse=True) and pis[0] == max(e.pi for e in result.sites.values())
    assert result.mean_site_pi == pytest.approx(np.mean([e.pi for e in result.sites.values()]))
    # The overall grade is that of the per-period means over the sites (as the paper's Table 2).
    means = {p: {k: np.mean([v[p][k] for v in sites.values()]) for k in we.INDICATORS} for p in we.SAMPLED_PERIODS}
    assert result.overall.pi == pytest.approx(we.evaluate_site(means).pi)
    d = json.loads(json.dumps(result.to_dict()))
    assert d["site_count"] == 20 and len(d["sites"]) == 20 and d["overall"]["class"] in we.CLASS_NAMES


def test_results_are_json_ready():
    (site,) = read_samples(TABLE2).values()
    d = json.loads(json.dumps(we.evaluate_site(site, site="s1").to_dict()))
    assert d["site"] == "s1" and d["periods"]["flood"]["indicator_memberships"]["TP"]["III"] > 0.5
    assert d["periods"]["flood"]["single_factor_classes"]["TP"] == "III"
    assert set(d["period_weights"]) == set(we.PERIODS) and d["consistency_ratio"] < 0.1


# -- bad input -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("values, message", [
    ({**CLEAN, "Pb": 0.01}, "unknown indicator"),
    ({k: v for k, v in CLEAN.items() if k != "DO"}, "missing indicator.*DO"),
    ({**CLEAN, "TP": -0.1}, "TP cannot be negative"),
    ({**CLEAN, "COD": float("nan")}, "COD must be finite"),
    ({**CLEAN, "NH3N": float("inf")}, "NH3N must be finite"),
    ({**CLEAN, "DO": "high"}, "DO must be a number"),
    ({**CLEAN, "pH": 15.0}, "pH must lie in 0-14"),
])
def test_bad_samples_raise_clear_errors(values, message):
    with pytest.raises(we.WaterEvaluationError, match=message):
        we.evaluate_sample(values)


def test_other_bad_input_raises_clear_errors():
    with pytest.raises(we.WaterEvaluationError, match="unknown period.*'monsoon'"):
        we.evaluate_site({"monsoon": CLEAN})
    with pytest.raises(we.WaterEvaluationError, match="site 3: missing indicator"):
        we.evaluate_watershed({3: {"dry": {"pH": 7.0}}})
    with pytest.raises(we.WaterEvaluationError, match="unknown waterbody"):
        we.evaluate_sample(CLEAN, "sea")
    with pytest.raises(we.WaterEvaluationError, match="unknown indicator 'Hg'"):
        we.memberships("Hg", 0.1)
    with pytest.raises(we.WaterEvaluationError, match="pH is a pass/fail gate"):
        we.evaluate_sample(CLEAN, indicator_weights={"pH": 1.0, "TP": 1.0})
    with pytest.raises(we.WaterEvaluationError, match="at least one site"):
        we.evaluate_watershed({})
    assert issubclass(we.WaterEvaluationError, ValueError)


# -- CSV -----------------------------------------------------------------------------------------------------
def test_csv_averages_repeated_samples_and_skips_comments():
    text = """# two samples of site 6 in the dry season
site,period,pH,COD,TP,NH3-N,DO

6,dry,7.0,20,0.30,1.0,4.0
  # an indented comment
6,dry,7.2,24,0.40,1.2,5.0
12,Flat,7.1,22,0.2,1.1,3.8
"""
    samples = parse_samples(text.splitlines())
    assert set(samples) == {6, 12}
    assert samples[6]["dry"] == pytest.approx({"pH": 7.1, "COD": 22.0, "TP": 0.35, "NH3N": 1.1, "DO": 4.5})
    assert samples[12]["normal"]["DO"] == 3.8


def test_csv_without_a_site_column_is_one_site():
    samples = read_samples(TABLE2)
    assert list(samples) == [1] and set(samples[1]) == set(we.PERIODS)
    assert samples[1]["normal"]["TP"] == pytest.approx(0.0156)


@pytest.mark.parametrize("text, line, message", [
    ("site,period,pH,COD,TP,NH3N,DO\n1,dry,7,12,x,0.3,6\n", 2, "TP is not a number"),
    ("# c\nsite,period,pH,COD,TP,NH3N,DO\n1,dry,7,12,0.1,0.3,6\n1,dry,7,12\n", 4, "expected 7 values"),
    ("period,pH,COD,TP,NH3N,DO\nspring,7,12,0.1,0.3,6\n", 2, "unknown period 'spring'"),
    ("period,pH,COD,TP,NH3N,DO,colour\n", 1, "unknown column 'colour'"),
    ("period,pH,COD,TP,DO\n", 1, "missing column.*NH3N"),
    ("period,pH,COD,TP,NH3N,DO\ndry,7,12,-0.1,0.3,6\n", 2, "TP must be a finite, non-negative"),
    ("period,pH,COD,TP,NH3N,DO\ndry,7,12,nan,0.3,6\n", 2, "TP must be a finite"),
    ("period,pH,COD,TP,NH3N,DO\ndry,17,12,0.1,0.3,6\n", 2, "pH must lie in 0-14"),
])
def test_malformed_csv_names_the_line(text, line, message):
    with pytest.raises(WaterCsvError, match=message) as info:
        parse_samples(text.splitlines(), "f.csv")
    assert info.value.line == line and str(info.value).startswith(f"f.csv:{line}: ")


def test_empty_or_missing_files_are_refused(tmp_path):
    with pytest.raises(WaterCsvError, match="no header row"):
        parse_samples(["# only a comment"], "f.csv")
    with pytest.raises(WaterCsvError, match="no samples"):
        parse_samples(["period,pH,COD,TP,NH3N,DO"], "f.csv")
    with pytest.raises(WaterCsvError, match="cannot read"):
        read_samples(tmp_path / "absent.csv")


# -- the `evaluate water` command ---------------------------------------------------------------------------
def run_cli(*argv: str) -> tuple[int, str, str]:
    parser = argparse.ArgumentParser(prog="uavcluster evaluate")
    evaluate_cli.add_arguments(parser)
    out, err = io.StringIO(), io.StringIO()
    code = evaluate_cli.run(parser.parse_args(list(argv)), out=out, err=err)
    return code, out.getvalue(), err.getvalue()


def write_demo_csv(path: Path) -> Path:
    lines = ["# demo world truth", "site,period,pH,COD,TP,NH3N,DO"]
    for s in demo_sites():
        for period, v in s["periods"].items():
            lines.append(",".join([str(s["id"]), period, *(str(v[k]) for k in we.INDICATORS)]))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_cli_table2_prints_a_class_two_table():
    code, out, err = run_cli("water", str(TABLE2))
    assert code == 0 and err == ""
    row = next(line for line in out.splitlines() if line.startswith("1 "))
    assert row.split()[1] == "II" and 0.10 <= float(row.split()[2]) <= 0.25
    assert "Watershed: class II" in out and "Mild pollution (PI > 0.4): none" in out


def test_cli_json_for_the_demo_world_flags_sites_six_and_twelve(tmp_path):
    code, out, _ = run_cli("water", str(write_demo_csv(tmp_path / "demo.csv")), "--json")
    assert code == 0
    d = json.loads(out)
    assert d["site_count"] == 20 and sorted(d["mild_pollution_sites"]) == [6, 12]
    assert d["period_weights"]["consistency_ratio"] < 0.1
    by_site = {s["site"]: s for s in d["sites"]}
    assert by_site[6]["pi"] > 0.4 and by_site[12]["pi"] > 0.4 and by_site[1]["pi"] < 0.4


def test_cli_text_for_the_demo_world_lists_the_polluted_sites(tmp_path):
    code, out, _ = run_cli("water", str(write_demo_csv(tmp_path / "demo.csv")))
    assert code == 0
    summary = next(line for line in out.splitlines() if line.startswith("Mild pollution"))
    assert "site 6 " in summary and "site 12 " in summary and "site 13 " not in summary


def test_cli_lake_limits_make_the_same_water_worse():
    _, river, _ = run_cli("water", str(TABLE2), "--json")
    _, lake, _ = run_cli("water", str(TABLE2), "--json", "--waterbody", "lake")
    assert json.loads(lake)["overall"]["pi"] > json.loads(river)["overall"]["pi"]


def test_cli_malformed_file_gives_a_clear_error_naming_the_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("site,period,pH,COD,TP,NH3N,DO\n1,dry,7,12,0.1,0.3,6\n2,dry,7,twelve,0.1,0.3,6\n")
    code, out, err = run_cli("water", str(bad))
    assert code == 2 and out == ""
    assert err.strip() == f"error: {bad}:3: COD is not a number: 'twelve'"
    code, _, err = run_cli("water", str(tmp_path / "absent.csv"))
    assert code == 2 and "cannot read" in err
