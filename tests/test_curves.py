"""AU temporal curves: the unimodal bump's properties, multi-bump sums, validation, clip sampling."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from faceapp.core.curves import AUCurve, Clip, MultiCurve, curve_from_bumps, frame_times, sample_clip
from faceapp.errors import CurveError, FaceappError


@st.composite
def curves(draw):
    onset = draw(st.floats(0.0, 5.0))
    rise = draw(st.floats(1e-3, 3.0))
    fall = draw(st.floats(1e-3, 3.0))
    return AUCurve(onset=onset, peak=onset + rise, offset=onset + rise + fall,
                   amplitude=draw(st.floats(0.0, 1.0)),
                   acceleration=draw(st.floats(0.0, 1.0)), deceleration=draw(st.floats(0.0, 1.0)))


@settings(max_examples=200, deadline=None)
@given(curves())
def test_curve_is_zero_outside_and_exact_at_peak(curve):
    before = np.linspace(curve.onset - 2.0, curve.onset, 50)
    after = np.linspace(curve.offset, curve.offset + 2.0, 50)
    assert np.all(curve.sample(before) == 0.0)
    assert np.all(curve.sample(after) == 0.0)
    assert curve.sample([curve.peak])[0] == curve.amplitude
    assert curve.maximum == curve.amplitude


@settings(max_examples=200, deadline=None)
@given(curves())
def test_curve_is_unimodal(curve):
    rise = curve.sample(np.linspace(curve.onset, curve.peak, 400))
    fall = curve.sample(np.linspace(curve.peak, curve.offset, 400))
    tolerance = 1e-12
    assert np.all(np.diff(rise) >= -tolerance), "the rise must never go down"
    assert np.all(np.diff(fall) <= tolerance), "the fall must never go up"
    everywhere = curve.sample(np.linspace(curve.onset - 1, curve.offset + 1, 2000))
    assert everywhere.min() >= 0.0
    assert everywhere.max() <= curve.amplitude + tolerance


@settings(max_examples=200, deadline=None)
@given(curves(), st.floats(0.0, 1.0))
def test_curve_is_continuous(curve, where):
    # Lipschitz: the slope never exceeds 3 * amplitude / min(rise, fall) (module docstring),
    # so nearby times give nearby weights, including across onset, peak and offset
    bound = 3.0 * curve.amplitude / min(curve.rise_duration, curve.fall_duration)
    for knot in (curve.onset, curve.peak, curve.offset, curve.onset + where * (curve.offset - curve.onset)):
        h = 1e-7 * max(1.0, knot)
        left, right = curve.sample([knot - h, knot + h])
        assert abs(right - left) <= bound * 2 * h * (1 + 1e-6) + 1e-12


def test_acceleration_and_deceleration_set_the_end_slopes():
    for a, d in [(0.0, 0.0), (0.5, 0.25), (1.0, 1.0)]:
        curve = AUCurve(onset=0.2, peak=0.6, offset=1.4, amplitude=0.8, acceleration=a, deceleration=d)
        h = 1e-6
        start_slope = (curve.sample([0.2 + h])[0] - 0.0) / h
        end_slope = (0.0 - curve.sample([1.4 - h])[0]) / h
        assert start_slope == pytest.approx(3 * a * 0.8 / 0.4, abs=1e-3)
        assert end_slope == pytest.approx(-3 * d * 0.8 / 0.8, abs=1e-3)
        # a smooth maximum: zero slope on both sides of the peak
        assert (curve.sample([0.6])[0] - curve.sample([0.6 - h])[0]) / h == pytest.approx(0.0, abs=1e-4)
        assert (curve.sample([0.6 + h])[0] - curve.sample([0.6])[0]) / h == pytest.approx(0.0, abs=1e-4)
    # a higher acceleration rises faster early on
    slow = AUCurve(0.0, 1.0, 2.0, 1.0, acceleration=0.0)
    fast = AUCurve(0.0, 1.0, 2.0, 1.0, acceleration=1.0)
    assert fast.sample([0.2])[0] > slow.sample([0.2])[0]


def test_sample_is_vectorised_and_keeps_the_shape():
    curve = AUCurve(0.1, 0.4, 0.9)
    grid = np.linspace(0, 1, 12).reshape(3, 4)
    values = curve.sample(grid)
    assert values.shape == (3, 4)
    assert np.array_equal(values.ravel(), curve.sample(grid.ravel()))
    assert np.shape(curve.sample(0.4)) == ()


@pytest.mark.parametrize("kwargs, message", [
    (dict(onset=0.5, peak=0.4, offset=1.0), "onset latency 0.5 s is after the peak latency 0.4 s"),
    (dict(onset=0.1, peak=0.6, offset=0.5), "peak latency 0.6 s is after the offset latency 0.5 s"),
    (dict(onset=-0.1, peak=0.4, offset=1.0), "negative"),
    (dict(onset=0.3, peak=0.3, offset=1.0), "rise duration is zero"),
    (dict(onset=0.1, peak=0.3, offset=0.3), "fall duration is zero"),
    (dict(onset=0.1, peak=0.3, offset=1.0, amplitude=1.2), "peak amplitude 1.2 is outside [0, 1]"),
    (dict(onset=0.1, peak=0.3, offset=1.0, amplitude=-0.1), "peak amplitude -0.1 is outside"),
    (dict(onset=0.1, peak=0.3, offset=1.0, acceleration=1.5), "acceleration 1.5 is outside [0, 1]"),
    (dict(onset=0.1, peak=0.3, offset=1.0, deceleration=-0.5), "deceleration -0.5 is outside"),
    (dict(onset=0.1, peak=float("nan"), offset=1.0), "peak must be finite"),
    (dict(onset=0.1, peak=0.3, offset=float("inf")), "offset must be finite"),
    (dict(onset="soon", peak=0.3, offset=1.0), "onset must be a number"),
])
def test_invalid_parameters_raise_specific_curve_errors(kwargs, message):
    with pytest.raises(CurveError, match=None) as raised:
        AUCurve(**kwargs)
    assert message in str(raised.value)
    assert isinstance(raised.value, FaceappError)
    assert "\n" not in str(raised.value)


def test_multi_curve_is_the_sum_of_its_bumps_with_an_exact_maximum():
    first = AUCurve(0.0, 0.3, 0.7, 0.6, 0.2, 0.4)
    second = AUCurve(0.5, 0.8, 1.2, 0.5, 0.9, 0.1)
    both = MultiCurve((first, second))
    t = np.linspace(-0.5, 2.0, 20001)
    assert np.allclose(both.sample(t), first.sample(t) + second.sample(t), rtol=0, atol=1e-15)
    dense = both.sample(np.linspace(0, 1.2, 1_000_001))
    assert both.maximum >= dense.max() - 1e-12
    assert both.maximum == pytest.approx(dense.max(), abs=1e-9)
    assert both.sample([both.peak])[0] == pytest.approx(both.maximum, abs=1e-12)
    assert (both.onset, both.offset) == (0.0, 1.2)


def test_multi_curve_refuses_sums_above_the_amplitude_range():
    with pytest.raises(CurveError, match="add up to 1.1"):
        MultiCurve((AUCurve(0.0, 0.5, 1.0, 0.6), AUCurve(0.0, 0.5, 1.0, 0.5)))
    # touching exactly 1 is fine
    MultiCurve((AUCurve(0.0, 0.5, 1.0, 0.5), AUCurve(0.0, 0.5, 1.0, 0.5)))
    with pytest.raises(CurveError, match="at least one bump"):
        MultiCurve(())
    with pytest.raises(CurveError, match="made of AU curves"):
        MultiCurve((AUCurve(0, 1, 2), "bump"))


@settings(max_examples=60, deadline=None)
@given(st.lists(curves(), min_size=2, max_size=4))
def test_multi_curve_maximum_matches_dense_sampling(bumps):
    scale = 1.0 / max(1.0, sum(b.amplitude for b in bumps))  # keep the sum within [0, 1]
    bumps = [AUCurve(b.onset, b.peak, b.offset, b.amplitude * scale, b.acceleration, b.deceleration) for b in bumps]
    multi = MultiCurve(tuple(bumps))
    grid = np.unique(np.concatenate([np.linspace(multi.onset, multi.offset, 200_001),
                                     [b.peak for b in bumps]]))
    dense = multi.sample(grid).max()
    assert multi.maximum >= dense - 1e-12
    assert multi.maximum <= dense + 1e-6


def test_curve_from_bumps():
    one = AUCurve(0, 1, 2)
    assert curve_from_bumps([one]) is one
    assert isinstance(curve_from_bumps([one, AUCurve(2, 3, 4)]), MultiCurve)


def test_sample_clip_columns_follow_the_mapping_order():
    curves_by_key = {"AU12": AUCurve(0.0, 0.5, 1.0), "AU6": AUCurve(0.2, 0.7, 1.2, 0.8)}
    times, weights = sample_clip(curves_by_key, fps=24, frames=30)
    assert times.shape == (30,) and weights.shape == (30, 2)
    assert np.array_equal(times, np.arange(30) / 24)
    assert np.array_equal(weights[:, 1], curves_by_key["AU6"].sample(times))
    assert times[12] == 0.5 and weights[12, 0] == 1.0


@pytest.mark.parametrize("fps, frames, message", [
    (0, 30, "fps must be positive"), (-24, 30, "fps must be positive"), (float("nan"), 30, "fps must be finite"),
    (24, 0, "positive integer"), (24, 2.5, "positive integer"), (24, True, "positive integer"),
])
def test_frame_timing_is_validated(fps, frames, message):
    with pytest.raises(CurveError, match=message):
        frame_times(fps, frames)


def test_clip_defaults_timing_and_unfinished_keys():
    clip = Clip("smile", {"AU12": AUCurve(0.0, 0.5, 1.0), "AU6": AUCurve(0.2, 0.7, 1.5)})
    assert (clip.fps, clip.frames) == (24.0, 30)
    assert clip.keys == ("AU12", "AU6")
    assert clip.duration == pytest.approx(1.25)
    assert clip.unfinished_keys() == ("AU6",)  # still active after the last frame at 29/24 s
    faster = clip.with_timing(fps=12, frames=10)
    times, weights = faster.sample()
    assert len(times) == 10 and times[-1] == 9 / 12
    with pytest.raises(CurveError, match="non-empty name"):
        Clip(" ", {"AU12": AUCurve(0, 1, 2)})
    with pytest.raises(CurveError, match="not a curve"):
        Clip("x", {"AU12": (0, 1, 2)})
