"""Emotion presets (resources/emotions.json) and emotion-set files: contents, round trip, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from faceapp.core.curves import AUCurve, Clip, MultiCurve
from faceapp.errors import EmotionSetError
from faceapp.io import emotions as emotions_io
from faceapp.io.emotions import (BASIC_EMOTIONS, default_emotions_path, format_emotions, load_emotions,
                                 parse_emotions, save_emotions, select_clips)
from faceapp.io.template import load_template


@pytest.fixture(scope="module")
def template_keys():
    return tuple(entry.key for entry in load_template().aus)


def test_presets_are_the_six_basic_emotions_on_template_au_keys(template_keys):
    clips = load_emotions(known_keys=template_keys)
    assert tuple(clips) == BASIC_EMOTIONS
    for name, clip in clips.items():
        assert (clip.fps, clip.frames) == (24.0, 30), name
        assert len(clip.keys) >= 2, name
        assert clip.source and clip.description, name
        times, weights = clip.sample()
        assert weights.max() > 0.3, f"{name} barely moves"
        assert np.all(weights[-1] == 0.0), f"{name} does not return to neutral by its last frame"
        assert np.all(weights[0] == 0.0), f"{name} does not start from neutral"
        # not all AUs start and stop together
        onsets = {round(c.onset, 6) for c in clip.curves.values()}
        offsets = {round(c.offset, 6) for c in clip.curves.values()}
        assert len(onsets) > 1 or len(offsets) > 1, name


def test_presets_follow_the_facs_prototypes():
    clips = load_emotions()
    expected = {"happiness": {"AU6", "AU12"}, "surprise": {"AU1", "AU2", "AU5", "AU27"},
                "fear": {"AU1", "AU2", "AU4", "AU5", "AU7", "AU20", "AU27"},
                "disgust": {"AU9", "AU10", "AU15", "AU16"}, "anger": {"AU4", "AU5", "AU7", "AU24"},
                "sadness": {"AU1", "AU4", "AU15", "AU17"}}
    for name, keys in expected.items():
        assert set(clips[name].keys) == keys, name
    # the substitutions for AUs the source lacks are said in the file
    assert "AU23" in clips["anger"].source and "AU24" in clips["anger"].source
    assert "AU26" in clips["surprise"].source and "AU26" in clips["fear"].source


def test_happiness_cheek_raiser_starts_later_and_lasts_longer_than_the_smile():
    happiness = load_emotions()["happiness"]
    au6, au12 = happiness.curves["AU6"], happiness.curves["AU12"]
    assert au6.onset > au12.onset
    assert au6.offset - au6.onset > au12.offset - au12.onset
    assert au6.peak > au12.peak


def test_presets_file_is_schema_versioned_and_cites_its_sources():
    document = json.loads(default_emotions_path().read_text())
    assert document["schema"] == "faceapp-emotions" and document["version"] == 1
    assert "EMFACS" in document["about"] and "figure 11" in document["about"]
    for entry in document["emotions"].values():
        assert "Ekman" in entry["source"] or "EMFACS" in entry["source"]


def test_save_and_load_round_trip_with_multi_bump_curves(tmp_path):
    clips = {
        "blink_twice": Clip("blink_twice", {"AU45": MultiCurve((AUCurve(0.0, 0.1, 0.2, 1.0, 1.0, 0.0),
                                                                 AUCurve(0.5, 0.6, 0.7, 0.9, 0.3, 0.7)))},
                            fps=30, frames=25, description="two blinks", source="test"),
        "smirk": Clip("smirk", {"AU12L": AUCurve(0.1, 0.4, 0.9, 0.7, 0.2, 0.8)}),
    }
    path = save_emotions(tmp_path / "mine.json", clips, about="my set")
    loaded = load_emotions(path)
    assert tuple(loaded) == ("blink_twice", "smirk")
    for name in clips:
        original, back = clips[name], loaded[name]
        assert (back.fps, back.frames, back.description, back.source) == \
               (original.fps, original.frames, original.description, original.source)
        assert np.array_equal(back.sample()[1], original.sample()[1])
    assert isinstance(loaded["blink_twice"].curves["AU45"], MultiCurve)
    assert json.loads(path.read_text())["about"] == "my set"
    # the shipped presets survive a round trip unchanged
    presets = load_emotions()
    again = load_emotions(save_emotions(tmp_path / "presets.json", presets))
    for name in presets:
        assert np.array_equal(presets[name].sample()[1], again[name].sample()[1])


def test_save_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "set.json"
    clips = {"smirk": Clip("smirk", {"AU12L": AUCurve(0.1, 0.4, 0.9)})}
    save_emotions(path, clips)
    before = path.read_bytes()

    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("faceapp.io.atomic.os.replace", broken_replace)
    bigger = {"smirk": clips["smirk"], "other": Clip("other", {"AU1": AUCurve(0, 0.2, 0.5)})}
    with pytest.raises(OSError):
        save_emotions(path, bigger)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set.json"], "a temporary file was left behind"


def _document(**aus):
    return {"schema": "faceapp-emotions", "version": 1,
            "emotions": {"joy": {"aus": aus or {"AU12": {"onset": 0.1, "peak": 0.4, "offset": 0.9}}}}}


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(schema="something-else"), "not a faceapp emotion set"),
    (lambda d: d.update(version=2), "version 2 is newer than this faceapp reads (1)"),
    (lambda d: d.update(version="1"), "version must be an integer"),
    (lambda d: d.update(emotions={}), "'emotions' must be a non-empty object"),
    (lambda d: d["emotions"]["joy"].update(aus={}), "joy: 'aus' must be a non-empty object"),
    (lambda d: d["emotions"]["joy"].update(colour="red"), "joy: unknown field(s) colour"),
    (lambda d: d["emotions"]["joy"]["aus"]["AU12"].update(onset=0.5), "joy AU12: onset latency 0.5 s is after the peak"),
    (lambda d: d["emotions"]["joy"]["aus"]["AU12"].update(amplitude=3), "joy AU12: peak amplitude 3 is outside"),
    (lambda d: d["emotions"]["joy"]["aus"]["AU12"].update(speed=3), "joy AU12: unknown curve parameter(s) speed"),
    (lambda d: d["emotions"]["joy"]["aus"]["AU12"].pop("offset"), "joy AU12: missing offset"),
    (lambda d: d["emotions"]["joy"]["aus"]["AU12"].update(peak="0.4"), "joy AU12: peak must be a number"),
    (lambda d: d["emotions"]["joy"]["aus"].update(AU6={"bumps": []}), "joy AU6: 'bumps' must be a non-empty list"),
    (lambda d: d["emotions"]["joy"]["aus"].update(
        AU6={"bumps": [{"onset": 0, "peak": 0.5, "offset": 1}, {"onset": 0, "peak": 0.5, "offset": 1}]}),
     "joy AU6: the bumps add up to 2"),
    (lambda d: d["emotions"]["joy"].update(fps=0), "joy: fps must be positive"),
    (lambda d: d["emotions"]["joy"].update(frames=-3), "joy: the frame count must be a positive integer"),
])
def test_bad_documents_raise_specific_errors(mutate, message):
    document = _document()
    mutate(document)
    with pytest.raises(EmotionSetError) as raised:
        parse_emotions(document, origin="mine.json")
    assert message in str(raised.value)
    assert str(raised.value).startswith("mine.json")


def test_unknown_au_keys_are_reported_against_the_known_list(template_keys):
    document = _document(AU12={"onset": 0.1, "peak": 0.4, "offset": 0.9}, AU99={"onset": 0.1, "peak": 0.4, "offset": 0.9},
                         AU23={"onset": 0.1, "peak": 0.4, "offset": 0.9})
    with pytest.raises(EmotionSetError, match=r"joy: unknown AU key\(s\) AU99, AU23 \(known: AU1, AU1L"):
        parse_emotions(document, known_keys=template_keys, origin="mine.json")
    assert "AU99" in parse_emotions(document)["joy"].keys  # no list: no check


def test_file_errors(tmp_path):
    with pytest.raises(EmotionSetError, match="no such file"):
        load_emotions(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"schema": "faceapp-emotions",\n "version": 1,,}')
    with pytest.raises(EmotionSetError, match=r"bad.json: not valid JSON \(line 2, column"):
        load_emotions(bad)
    with pytest.raises(EmotionSetError, match="same name"):
        format_emotions([Clip("a", {"AU1": AUCurve(0, 1, 2)}), Clip("a", {"AU2": AUCurve(0, 1, 2)})])


def test_select_clips():
    clips = load_emotions()
    assert tuple(select_clips(clips, "all")) == BASIC_EMOTIONS
    assert tuple(select_clips(clips, "anger, happiness")) == ("anger", "happiness")
    assert tuple(select_clips(clips, ["sadness"])) == ("sadness",)
    with pytest.raises(EmotionSetError, match=r"unknown emotion\(s\) joy \(available: happiness"):
        select_clips(clips, "joy")
    assert emotions_io.EMOTIONS_VERSION == 1
