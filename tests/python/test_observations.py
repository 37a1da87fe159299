"""beamcal.observations helpers."""
import numpy as np
from hypothesis import given, strategies as st

from beamcal.observations import every_kth_per_group


def test_every_kth_per_group_thins_large_groups_only():
    key = np.array([3, 3, 3, 3, 1, 1, 2, 3, 3, 1])
    np.testing.assert_array_equal(every_kth_per_group(key, 2), [0, 3, 4, 6, 9])
    np.testing.assert_array_equal(every_kth_per_group(key, 10), np.arange(10))
    assert len(every_kth_per_group(np.zeros(0, np.int64), 5)) == 0


@given(st.lists(st.integers(0, 6), max_size=300), st.integers(1, 40))
def test_every_kth_per_group_keeps_about_cap_of_each(keys, cap):
    key = np.asarray(keys, np.int64)
    kept = every_kth_per_group(key, cap)
    assert np.all(np.diff(kept) > 0)
    for g in np.unique(key):
        size = int(np.count_nonzero(key == g))
        got = int(np.count_nonzero(key[kept] == g))
        assert got == (size if size <= cap else -(-size // -(-size // cap)))
        assert 1 <= got <= max(cap, 1)


def test_thin_per_group_keeps_small_groups_whole_and_about_cap_of_large_ones():
    from beamcal.observations import thin_per_group
    rng = np.random.default_rng(5)
    group = np.concatenate([np.full(50, 0), np.full(100000, 1), np.full(7, -1), np.full(30000, 3)])
    group = group[rng.permutation(len(group))]
    keep = thin_per_group(group, 2000)
    assert np.all(keep[group == 0]) and not np.any(keep[group == -1])
    for k in (1, 3):
        assert abs(int(np.count_nonzero(keep[group == k])) - 2000) < 4 * np.sqrt(2000)
    assert np.array_equal(keep, thin_per_group(group, 2000))          # the same rows every time
    assert not thin_per_group(np.full(5, -1), 10).any() and len(thin_per_group(np.zeros(0, np.int64), 3)) == 0


@given(st.lists(st.integers(0, 2 ** 20), max_size=400), st.sampled_from([np.int64, np.int32, np.uint32]))
def test_stable_argsort_is_numpys_stable_order(keys, dtype):
    from beamcal.observations import stable_argsort
    key = np.asarray(keys, dtype)
    np.testing.assert_array_equal(stable_argsort(key), np.argsort(key, kind="stable"))


def test_stable_argsort_outside_the_radix_range_falls_back():
    from beamcal.observations import stable_argsort
    rng = np.random.default_rng(2)
    for key in (rng.integers(-5, 5, 1000), rng.integers(0, 2 ** 40, 1000), rng.normal(size=50)):
        np.testing.assert_array_equal(stable_argsort(key), np.argsort(key, kind="stable"))
