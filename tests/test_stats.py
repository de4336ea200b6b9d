"""znsac.stats: hand-worked aggregates and verdicts on small literal score tables."""

import numpy as np
import pandas as pd
import pytest
import scipy.stats

from znsac import stats
from znsac.errors import ConfigError


def table(cells: dict[tuple[str, str], list[float]]) -> pd.DataFrame:
    return pd.DataFrame([{"variant": v, "dataset_name": t, "seed": i, "score": s}
                         for (v, t), scores in cells.items() for i, s in enumerate(scores)])


# A leads on t1 by 5 (each cell mean within +-1 under any resampling of its 3 seeds), B leads on t2 by 10;
# t3 has runs of A only.
CELLS = {("A", "t1"): [10.0, 11.0, 12.0], ("A", "t2"): [20.0, 21.0, 22.0], ("A", "t3"): [99.0, 99.0, 99.0],
         ("B", "t1"): [5.0, 6.0, 7.0], ("B", "t2"): [30.0, 31.0, 32.0]}


def test_interquartile_mean_is_scipys_trim_mean():
    x = np.array([100.0, 1, 7, 2, 6, 3, 5, 4])
    assert stats.interquartile_mean(x) == 4.5  # sorted 1..7, 100: cut 2 each end -> 3, 4, 5, 6
    rng = np.random.default_rng(0)
    for n in (1, 3, 4, 5, 9, 30):
        y = rng.normal(size=n)
        assert stats.interquartile_mean(y) == pytest.approx(scipy.stats.trim_mean(y, 0.25))
    m = rng.normal(size=(6, 9))
    np.testing.assert_allclose(stats.interquartile_mean(m, axis=1), scipy.stats.trim_mean(m, 0.25, axis=1))


def test_aggregate_over_the_common_datasets():
    agg = stats.aggregate(table(CELLS), n_boot=500).set_index("variant")
    assert agg.loc["A", "n_tasks"] == 2 and agg.loc["A", "n_runs"] == 6  # t3 (A only) left out
    assert agg.loc["A", "mean"] == pytest.approx(16.0) and agg.loc["B", "mean"] == pytest.approx(18.5)
    assert agg.loc["A", "iqm"] == pytest.approx(16.0)  # 10, 11, 12, 20, 21, 22: one cut from each end
    assert agg.loc["B", "iqm"] == pytest.approx(18.5)  # 6, 7, 30, 31
    assert agg.loc["A", "mean_rank"] == 1.5 and agg.loc["B", "mean_rank"] == 1.5  # one win each
    for v in "AB":
        assert agg.loc[v, "mean_low"] <= agg.loc[v, "mean"] <= agg.loc[v, "mean_high"]
        assert agg.loc[v, "iqm_low"] <= agg.loc[v, "iqm"] <= agg.loc[v, "iqm_high"]
    # A alone: every dataset of A counts
    alone = stats.aggregate(table(CELLS), variants=["A"], n_boot=100)
    assert alone["n_tasks"].item() == 3 and alone["mean"].item() == pytest.approx((33 + 63 + 297) / 9)


def test_aggregate_ranks_the_better_variant_first():
    cells = {("A", "t1"): [3.0, 4.0], ("A", "t2"): [9.0, 9.5], ("B", "t1"): [1.0, 1.5], ("B", "t2"): [2.0, 2.5],
             ("C", "t1"): [2.0, 2.0], ("C", "t2"): [5.0, 5.0]}
    agg = stats.aggregate(table(cells), n_boot=200).set_index("variant")["mean_rank"]
    assert agg.to_dict() == {"A": 1.0, "B": 3.0, "C": 2.0}
    ranks = stats.dataset_ranks(table(cells), ["C", "A", "B"])
    assert list(ranks.columns) == ["C", "A", "B"] and ranks.loc["t1"].tolist() == [2.0, 1.0, 3.0]


def test_compare_effect_interval_and_verdict():
    c = stats.compare(table(CELLS), "A", "B", n_boot=2000)
    assert c.tasks == ["t1", "t2"] and c.wins == 1 and c.min_seeds == 3
    assert c.effect == pytest.approx((5 - 10) / 2)
    # any resampling keeps t1's lead in [3, 7] and t2's in [-12, -8]: the mean lead lies in [-4.5, -0.5]
    assert -4.5 <= c.low <= c.effect <= c.high <= -0.5
    assert c.verdict == stats.NOT_SUPPORTED
    assert stats.compare(table(CELLS), "B", "A").verdict == stats.SUPPORTED  # the mirror: in [0.5, 4.5]
    assert stats.compare(table(CELLS), "A", "B", tasks=["t1"]).verdict == stats.SUPPORTED
    # "especially on t1": A's lead on t1 minus its lead on t2 is 5 - (-10) = 15, in [3 + 8, 7 + 12]
    inter = stats.compare(table(CELLS), "A", "B", tasks=["t1"], versus_tasks=["t2"])
    assert inter.effect == pytest.approx(15.0) and 11 <= inter.low <= inter.high <= 19
    assert inter.verdict == stats.SUPPORTED


def test_compare_overlap_one_seed_and_no_common_dataset_are_undecided():
    overlap = {("A", "t1"): [0.0, 10.0], ("B", "t1"): [4.0, 6.0]}
    assert stats.compare(table(overlap), "A", "B").verdict == stats.UNDECIDED
    one_seed = {("A", "t1"): [50.0], ("B", "t1"): [1.0, 2.0, 3.0]}
    c = stats.compare(table(one_seed), "A", "B")
    assert c.effect == pytest.approx(48.0) and c.min_seeds == 1 and c.verdict == stats.UNDECIDED
    two_seeds = {("A", "t1"): [50.0, 51.0], ("B", "t1"): [1.0, 2.0]}  # far apart, but two seeds decide nothing
    assert stats.compare(table(two_seeds), "A", "B").verdict == stats.UNDECIDED
    none = stats.compare(table({("A", "t1"): [1.0, 2.0], ("B", "t2"): [1.0, 2.0]}), "A", "B")
    assert none.tasks == [] and np.isnan(none.effect) and none.verdict == stats.UNDECIDED


def test_compare_is_invariant_to_a_common_shift_and_reproducible():
    rng = np.random.default_rng(1)
    cells = {(v, t): list(rng.normal(loc, 3, size=3)) for v, loc in (("A", 50), ("B", 45)) for t in ("t1", "t2", "t3")}
    base = stats.compare(table(cells), "A", "B")
    shifted = table(cells).assign(score=lambda d: d["score"] + 17.0)
    moved = stats.compare(shifted, "A", "B")
    assert (moved.effect, moved.low, moved.high) == pytest.approx((base.effect, base.low, base.high))
    again = stats.compare(table(cells), "A", "B")
    assert (again.low, again.high) == (base.low, base.high)


def test_verdict_reads_the_interval():
    assert stats.verdict(0.1, 3.0) == stats.SUPPORTED
    assert stats.verdict(-3.0, 0.0) == stats.NOT_SUPPORTED and stats.verdict(-3.0, -1.0) == stats.NOT_SUPPORTED
    assert stats.verdict(-1.0, 1.0) == stats.UNDECIDED
    assert stats.verdict(1.0, 2.0, enough_seeds=False) == stats.UNDECIDED
    assert stats.verdict(float("nan"), float("nan")) == stats.UNDECIDED


def test_nan_scores_are_dropped_and_a_missing_column_is_named():
    cells = table(CELLS)
    cells.loc[0, "score"] = float("nan")  # a run that diverged before its first evaluation
    assert stats.aggregate(cells, n_boot=50).set_index("variant").loc["A", "n_runs"] == 5
    with pytest.raises(ConfigError, match="'score'"):
        stats.aggregate(cells.drop(columns="score"))


def test_verdict_text_says_why_nothing_was_decided():
    from znsac import book

    c = stats.compare(table(CELLS), "A", "B")
    assert book.verdict_text(c).startswith("not supported: -2.5 [") and "2 datasets, 1 of 2 won" in book.verdict_text(c)
    lonely = stats.compare(table(CELLS), "A", "B", tasks=["t1"], versus_tasks=["t3"])  # t3 has no runs of B
    assert book.verdict_text(lonely) == "not decidable at this budget: no dataset to set against the 1 with runs of both"
    none = stats.compare(table({("A", "t1"): [1.0, 2.0, 3.0]}), "A", "B")
    assert book.verdict_text(none) == "not decidable at this budget: no dataset with runs of both"
    rows = book.verdict_table([("c", c), ("lonely", lonely), ("none", none)]).set_index("claim")["won"]
    assert rows.to_dict() == {"c": "1 of 2", "lonely": "–", "none": "–"}  # lonely: its 1 dataset was never compared


def test_range_rule_null_rate_meets_its_two_closed_forms_and_lies_between_them():
    # one new seed: its rank among n_ref + 1 draws is uniform, inside with probability (n - 1)/(n + 1)
    assert stats.range_rule_null_rate(3, 1, sims=400_000) == pytest.approx(2 / 4, abs=0.003)
    assert stats.range_rule_null_rate(5, 1, sims=400_000) == pytest.approx(4 / 6, abs=0.003)
    # many new seeds: their mean is the centre, outside only if all 3 reference seeds lie on one side
    assert stats.range_rule_null_rate(3, 400, sims=100_000) == pytest.approx(1 - 2 ** -2, abs=0.01)
    # the study's 3 against 3 lies strictly between
    mid = stats.range_rule_null_rate(3, 3)
    assert 0.5 + 0.05 < mid < 0.75 - 0.02
    assert stats.range_rule_null_rate(3, 3) == mid  # fixed seed: the book prints the same number
    with pytest.raises(ConfigError, match="n_ref >= 2"):
        stats.range_rule_null_rate(1, 3)
