"""WAV reading, resampling and bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from keepoff_dagster.formats import BadDataError, read_wav, wav_info, write_wav


def tone(rate: int, seconds: float, hz: float, channels: int = 2) -> np.ndarray:
    t = np.arange(int(rate * seconds)) / rate
    return np.repeat((0.5 * np.sin(2 * np.pi * hz * t))[:, None], channels, axis=1).astype(np.float32)


def test_round_trip_16_bit(tmp_path: Path) -> None:
    samples = tone(44_100, 0.2, 1000.0)
    write_wav(tmp_path / "a.wav", samples, 44_100)
    again, rate = read_wav(tmp_path / "a.wav")
    assert rate == 44_100 and again.shape == samples.shape
    assert np.abs(again - samples).max() < 1 / 32_000
    info = wav_info(tmp_path / "a.wav")
    assert (info.sample_rate, info.channels, info.subtype) == (44_100, 2, "PCM_16")


@pytest.mark.parametrize(("rate", "subtype"), [(48_000, "PCM_24"), (16_000, "PCM_16"), (96_000, "FLOAT")])
def test_other_rates_are_resampled_keeping_the_tone(tmp_path: Path, rate: int, subtype: str) -> None:
    sf.write(tmp_path / "b.wav", tone(rate, 1.0, 1000.0), rate, subtype=subtype)
    samples, out_rate = read_wav(tmp_path / "b.wav")
    assert out_rate == 44_100 and abs(samples.shape[0] - 44_100) <= 1
    spectrum = np.abs(np.fft.rfft(samples[:, 0]))
    assert abs(np.argmax(spectrum) * out_rate / samples.shape[0] - 1000.0) < 2.0
    _, native_rate = read_wav(tmp_path / "b.wav", sample_rate=None)
    assert native_rate == rate


def test_not_a_wav_and_wrong_channels(tmp_path: Path) -> None:
    path = tmp_path / "fake.wav"
    path.write_text("this is not audio")
    with pytest.raises(BadDataError, match=r"fake\.wav: not a readable audio file"):
        read_wav(path)
    with pytest.raises(BadDataError, match="fake.wav"):
        wav_info(path)
    write_wav(tmp_path / "mono.wav", tone(44_100, 0.1, 440.0, channels=1), 44_100)
    with pytest.raises(BadDataError, match="1 channels, expected 2"):
        read_wav(tmp_path / "mono.wav", channels=2)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_samples_are_refused_naming_the_sample(tmp_path: Path, value: float) -> None:
    samples = tone(44_100, 0.1, 440.0)
    samples[123, 1] = value
    sf.write(tmp_path / "f.wav", samples, 44_100, subtype="FLOAT")
    with pytest.raises(BadDataError, match=r"f\.wav: sample 123 of channel 1 is .* \(not a finite number\)"):
        read_wav(tmp_path / "f.wav")


def test_a_rate_below_the_features_is_refused_where_asked(tmp_path: Path) -> None:
    sf.write(tmp_path / "low.wav", tone(8_000, 0.5, 440.0), 8_000)
    with pytest.raises(BadDataError, match=r"low\.wav: recorded at 8000 Hz, below the 44100 Hz the features need"):
        read_wav(tmp_path / "low.wav", min_rate=44_100)
    assert read_wav(tmp_path / "low.wav")[1] == 44_100  # a plain read still resamples
