import numpy as np
import pytest

from stages.data.images import resize_images
from stages.data.sync import common_window, interp_signal, last_before, policy_times


def test_policy_times_rate_and_ends() -> None:
    t = policy_times(0.01, 1.0, 20.0)
    assert t[0] == 0.01 and t[-1] <= 1.0 + 1e-12
    assert np.allclose(np.diff(t), 0.05)
    assert len(t) == 20  # 0.01, 0.06, ..., 0.96
    assert len(policy_times(0.0, 1.0, 20.0)) == 21  # both ends included
    assert len(policy_times(1.0, 0.5, 20.0)) == 0
    with pytest.raises(ValueError):
        policy_times(0.0, 1.0, 0.0)


def test_interpolating_a_linear_function_is_exact() -> None:
    rng = np.random.default_rng(0)
    t_src = np.sort(rng.uniform(0, 2, 200))
    a, b = rng.normal(size=3), rng.normal(size=3)
    x_src = a + np.outer(t_src, b)  # (N, 3)
    t_dst = np.linspace(t_src[0], t_src[-1], 77)
    np.testing.assert_allclose(
        interp_signal(t_src, x_src, t_dst), a + np.outer(t_dst, b), atol=1e-12
    )


def test_resampling_at_source_times_returns_source() -> None:
    rng = np.random.default_rng(1)
    t_src = np.cumsum(rng.uniform(0.001, 0.01, 50))
    x_src = rng.normal(size=(50, 7))
    np.testing.assert_allclose(interp_signal(t_src, x_src, t_src), x_src, atol=1e-12)
    np.testing.assert_array_equal(last_before(t_src, t_src), np.arange(50))


def test_interp_refuses_to_extrapolate() -> None:
    t_src = np.array([0.0, 1.0])
    with pytest.raises(ValueError, match="extrapolate"):
        interp_signal(t_src, np.zeros((2, 1)), np.array([-0.1]))
    with pytest.raises(ValueError, match="increasing"):
        interp_signal(np.array([0.0, 0.0]), np.zeros((2, 1)), np.array([0.0]))


def test_last_before_never_looks_into_the_future() -> None:
    rng = np.random.default_rng(2)
    t_src = np.cumsum(rng.uniform(0.01, 0.05, 100))
    t_dst = np.sort(rng.uniform(t_src[0], t_src[-1] + 0.1, 300))
    idx = last_before(t_src, t_dst)
    assert np.all(t_src[idx] <= t_dst)  # never a future sample
    nxt = np.minimum(idx + 1, len(t_src) - 1)
    assert np.all((t_src[nxt] > t_dst) | (idx == len(t_src) - 1))  # and the latest one
    with pytest.raises(ValueError, match="precedes"):
        last_before(t_src, np.array([t_src[0] - 1e-3]))


def test_common_window_starts_at_latest_first_sample() -> None:
    fast = np.arange(0.0, 1.0, 0.002)
    camera = np.arange(0.01, 0.99, 1 / 30)
    t0, t1 = common_window([fast], [camera])
    assert t0 == 0.01 and t1 == fast[-1]  # a held stream does not bound the end
    t = policy_times(t0, t1, 20.0)
    last_before(camera, t)  # no target precedes the first frame
    interp_signal(fast, fast[:, None], t)  # and no interpolation extrapolates


def test_resize_area_average() -> None:
    rng = np.random.default_rng(3)
    x = rng.integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
    y = resize_images(x, 32)
    expected = x.reshape(4, 32, 2, 32, 2, 3).astype(np.float64).mean(axis=(2, 4))
    assert y.dtype == np.uint8 and y.shape == (4, 32, 32, 3)
    assert np.abs(y - expected).max() <= 0.5 + 1e-6
    z = resize_images(x, 48)  # non-integer factor keeps the mean and is deterministic
    assert abs(z.astype(float).mean() - x.mean()) < 0.5
    np.testing.assert_array_equal(z, resize_images(x, 48))
    np.testing.assert_array_equal(resize_images(x[0], 48), z[0])  # one live frame
    np.testing.assert_array_equal(resize_images(x, 64), x)
    const = np.full((2, 128, 128, 3), 200, np.uint8)
    np.testing.assert_array_equal(resize_images(const, 96), 200)
    with pytest.raises(ValueError):
        resize_images(x.astype(np.float32), 32)
