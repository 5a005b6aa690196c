import pytest

from stages.common.metrics import wilson_interval


@pytest.mark.parametrize(
    ("successes", "n", "lo", "hi"),
    [(0, 10, 0.0, 0.2775), (5, 10, 0.2366, 0.7634), (10, 10, 0.7225, 1.0), (1, 20, 0.0089, 0.2361)],
)
def test_known_values(successes: int, n: int, lo: float, hi: float) -> None:
    got = wilson_interval(successes, n)
    assert got == pytest.approx((lo, hi), abs=1e-4)


def test_edges_are_exact() -> None:
    assert wilson_interval(0, 7)[0] == 0.0
    assert wilson_interval(7, 7)[1] == 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_symmetric_and_contains_estimate() -> None:
    for n in (1, 5, 12, 20):
        for s in range(n + 1):
            lo, hi = wilson_interval(s, n)
            assert 0.0 <= lo <= s / n <= hi <= 1.0
            lo2, hi2 = wilson_interval(n - s, n)
            assert (lo, hi) == pytest.approx((1 - hi2, 1 - lo2))


def test_narrows_with_n_and_z() -> None:
    assert wilson_interval(50, 100)[1] - wilson_interval(50, 100)[0] < 0.2
    wide, narrow = wilson_interval(3, 10, z=2.576), wilson_interval(3, 10, z=1.0)
    assert wide[0] < narrow[0] and wide[1] > narrow[1]


@pytest.mark.parametrize(("successes", "n"), [(-1, 5), (6, 5), (0, -1)])
def test_rejects_impossible_counts(successes: int, n: int) -> None:
    with pytest.raises(ValueError):
        wilson_interval(successes, n)
