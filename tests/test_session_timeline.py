"""Timeline state: frames, stepping, playing in real time, looping."""

import pytest

from faceapp.session.timeline import Timeline


def test_set_step_and_clamp():
    timeline = Timeline(fps=24, frames=30, loop=False)
    seen = []
    timeline.frame_changed.connect(seen.append)
    timeline.set_frame(12)
    assert timeline.frame == 12 and timeline.time == pytest.approx(0.5)
    timeline.set_frame(99)
    assert timeline.frame == 29
    timeline.step(1)
    assert timeline.frame == 29  # not looping: stays at the end
    timeline.loop = True
    timeline.step(1)
    assert timeline.frame == 0
    timeline.step(-1)
    assert timeline.frame == 29
    timeline.set_time(0.26)
    assert timeline.frame == 6
    assert seen == [12, 29, 0, 29, 6]


def test_playing_keeps_real_time_and_loops():
    timeline = Timeline(fps=24, frames=30, loop=True)
    assert not timeline.advance(0.1)  # paused: nothing moves
    states = []
    timeline.playing_changed.connect(states.append)
    timeline.toggle()
    assert timeline.playing
    timeline.advance(0.5)
    assert timeline.frame == 12
    timeline.advance(1.0)  # past the end (1.25 s): wraps
    assert timeline.frame == int((1.5 % 1.25) * 24 + 1e-9)
    timeline.toggle()
    assert states == [True, False]


def test_playing_without_loop_stops_on_the_last_frame():
    timeline = Timeline(fps=10, frames=5, loop=False)
    timeline.play()
    timeline.advance(10.0)
    assert timeline.frame == 4 and not timeline.playing
    timeline.play()  # play again starts over
    assert timeline.frame == 0 and timeline.playing


def test_timing_change_and_bad_values():
    timeline = Timeline()
    timeline.set_frame(29)
    timeline.set_timing(24, 10)
    assert timeline.frame == 9 and timeline.frames == 10
    with pytest.raises(ValueError):
        Timeline(fps=0)
    with pytest.raises(ValueError):
        timeline.set_timing(24, 0)
