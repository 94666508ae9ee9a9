"""baselines.stats: the IQM, the seeded percentile bootstrap (scipy.stats.bootstrap) and the t-interval."""

import numpy as np
import pytest
from scipy import stats as sp

from baselines.stats import bootstrap_ci, bootstrap_ratio_ci, iqm, t_interval


def test_the_bootstrap_is_scipy_s_percentile_bootstrap_seeded():
    rng = np.random.default_rng(3)
    x = rng.lognormal(size=30)
    lo, hi = bootstrap_ci(x, np.mean, n_boot=4000, rng=7)
    ref = sp.bootstrap((x,), np.mean, n_resamples=4000, method="percentile", random_state=np.random.default_rng(7))
    assert (lo, hi) == (ref.confidence_interval.low, ref.confidence_interval.high)
    assert bootstrap_ci(x, np.mean, n_boot=4000, rng=7) == (lo, hi)  # the same sample, the same interval
    assert lo < np.mean(x) < hi
    # the t-interval of the mean is a neighbour of it for a sample this size
    m, h = t_interval(x)
    assert m == pytest.approx(np.mean(x)) and abs((hi - lo) / (2 * h) - 1) < 0.25


def test_the_ratio_interval_resamples_each_sample_alone_and_covers_the_ratio():
    rng = np.random.default_rng(0)
    x, y = rng.normal(2.0, 0.2, 40), rng.normal(1.0, 0.1, 25)
    lo, hi = bootstrap_ratio_ci(x, y, iqm)
    assert lo < iqm(x) / iqm(y) < hi and hi - lo < 0.5
    assert bootstrap_ratio_ci([2.0] * 3, [4.0] * 5) == (0.5, 0.5)


def test_t_interval_closed_form_and_edge_cases():
    m, h = t_interval([1.0, 2.0, 3.0])
    assert m == 2.0 and h == pytest.approx(4.302652729911275 * 1.0 / np.sqrt(3))
    assert np.isnan(t_interval([5.0])[1])
    with pytest.raises(ValueError, match="confidence"):
        t_interval([1.0, 2.0], confidence=1.0)
    with pytest.raises(ValueError, match="empty"):
        bootstrap_ci([])


def test_paired_cut_ci_resamples_the_pairs_together():
    from baselines.stats import paired_cut_ci

    rng = np.random.default_rng(3)
    base = rng.random(30) + 0.5
    lo, hi = paired_cut_ci(0.6 * base, base)  # every plant cut by 40 %: every resample too
    assert lo == pytest.approx(0.4) and hi == pytest.approx(0.4)
    err = base * (0.6 + 0.2 * rng.standard_normal(30))
    lo, hi = paired_cut_ci(err, base)
    cut = 1.0 - err.mean() / base.mean()
    assert lo < cut < hi and hi - lo < 0.3
    assert paired_cut_ci(err, base) == (lo, hi)  # seeded
    with pytest.raises(ValueError, match="same length"):
        paired_cut_ci(err[:5], base)
