"""The simulator's overlapping terrain sounds (docs/audio.md): each does what its setting says, and off they change
nothing."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import welch

from keepoff_dagster.formats import TERRAINS
from keepoff_dagster.presets import OVERLAPPING_SOUNDS, simulation
from keepoff_dagster.sim import audio
from keepoff_dagster.sim.audio import Character, asphalt, grass, gravel
from keepoff_dagster.sim.config import AudioSimConfig

RATE = 44_100
OVERLAP = {"terrain_variation": 0.5, "patch_share": 0.2, "quiet_share": 0.2}


def spectrum(sound: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return welch(sound, RATE, nperseg=2048)


def centroid(sound: np.ndarray) -> float:
    f, p = spectrum(sound)
    return float((f * p).sum() / p.sum())


def share_above(sound: np.ndarray, hz: float) -> float:
    f, p = spectrum(sound)
    return float(p[f > hz].sum() / p.sum())


def test_the_typical_character_is_the_default_sound_to_the_bit() -> None:
    speed = np.full(RATE, 0.9)
    for contact in (gravel, grass, asphalt):
        typical = contact(speed, RATE, np.random.default_rng(3), Character())
        assert np.array_equal(typical, contact(speed, RATE, np.random.default_rng(3)))


def test_each_character_moves_its_terrain_as_its_name_says() -> None:
    speed = np.full(RATE * 2, 1.0)

    def sound(contact, **character) -> np.ndarray:
        return contact(speed, RATE, np.random.default_rng(5), Character(**character))

    assert centroid(sound(gravel, size=1.6)) < 0.8 * centroid(sound(gravel))  # larger stones ring lower
    assert share_above(sound(gravel, wet=0.8), 5000) < 0.6 * share_above(sound(gravel), 5000)  # wet gravel is duller
    assert np.std(sound(grass, size=1.6)) > 1.3 * np.std(sound(grass))  # long grass swishes louder
    assert share_above(sound(asphalt, wet=0.8), 1500) > 5 * share_above(sound(asphalt), 1500)  # a wet road's spray
    worn = sound(asphalt, size=1.6)
    f, p = spectrum(worn)
    f0, p0 = spectrum(sound(asphalt))
    tone = (f > 20) & (f < 40)  # the tread tone at 1 m/s: 28.6 Hz, weaker against the rolling noise on a worn road
    assert p[tone].max() / p[(f > 100) & (f < 600)].mean() < p0[tone].max() / p0[(f0 > 100) & (f0 < 600)].mean()


def test_quiet_stretches_cover_their_share_at_their_level() -> None:
    config = AudioSimConfig(quiet_share=0.2, quiet_db=(-20.0, -10.0), session_s=600.0)
    gain = audio._quiet_gain(np.random.default_rng(0), 600 * 1000, 1000, config)  # 600 s at 1 kHz
    quiet = gain < 0.5
    assert 0.1 < quiet.mean() < 0.3
    assert gain.min() >= 10 ** (-20 / 20) - 1e-9 and np.quantile(gain[quiet], 0.9) <= 10 ** (-10 / 20) + 0.05
    assert gain.max() == 1.0


def test_patches_cover_their_share_at_their_weight() -> None:
    config = AudioSimConfig(patch_share=0.2, patch_weight=(0.2, 0.4))
    patches = audio._patches(120_000, 0.005, config, np.random.default_rng(0))  # 600 s on the 5 ms grid
    heard = patches.max(axis=1)
    assert 0.1 < (heard > 0.1).mean() < 0.3
    assert heard.max() <= 0.4
    assert (np.count_nonzero(patches > 0, axis=1) >= 1).any()


def test_the_overlapping_sounds_are_off_by_default_and_in_the_tests_preset_and_on_in_the_demo_and_paper() -> None:
    assert not audio.overlapping(AudioSimConfig()) and not audio.overlapping(simulation("tiny").audio)
    for name in ("demo", "paper"):  # issue 44: every setting of OVERLAPPING_SOUNDS reaches the preset's audio
        preset = simulation(name).audio
        assert {k: getattr(preset, k) for k in OVERLAPPING_SOUNDS} == {
            k: tuple(v) if isinstance(v, tuple) else v for k, v in OVERLAPPING_SOUNDS.items()
        }
    assert audio.overlapping(AudioSimConfig(**OVERLAP)) and all(
        audio.overlapping(AudioSimConfig(**{k: v})) for k, v in OVERLAP.items()
    )


@pytest.mark.parametrize("setting", sorted(OVERLAP))
def test_a_session_with_an_overlapping_sound_is_the_same_for_the_same_seed_and_keeps_its_level(setting: str) -> None:
    config = AudioSimConfig(session_s=6.0, **{setting: OVERLAP[setting]})
    first = audio.terrain_session("gravel", config, (0.3, 1.5), np.random.default_rng(7))
    assert np.array_equal(first, audio.terrain_session("gravel", config, (0.3, 1.5), np.random.default_rng(7)))
    plain = audio.terrain_session("gravel", AudioSimConfig(session_s=6.0), (0.3, 1.5), np.random.default_rng(7))
    assert first.shape == plain.shape and first.dtype == np.float32
    assert 0.1 < np.std(first) / np.std(plain) < 3  # a quieter or different gravel, not silence or clipping


def test_a_drive_hears_patches_of_other_terrains_beneath_its_own() -> None:
    """All-asphalt codes (energy below 1 kHz): patches of grass or gravel bring energy above it to both wheels."""
    seconds, step = 40.0, 0.005
    codes = np.full((int(seconds / step), 2), TERRAINS.index("asphalt"))
    speed = np.full(int(seconds * RATE), 1.0)
    silent = {"motor_level_db": (-80.0, -80.0), "wind_level_db": (-80.0, -80.0), "hiss_level_db": (-80.0, -80.0)}
    plain = AudioSimConfig(**silent, distractors_per_min=0.0)
    patched = AudioSimConfig(**silent, distractors_per_min=0.0, patch_share=0.5)
    before = audio.traversal(codes, step, speed, plain, np.random.default_rng(2))
    after = audio.traversal(codes, step, speed, patched, np.random.default_rng(2))
    for wheel in range(2):
        assert share_above(after[:, wheel], 1000) > 2 * share_above(before[:, wheel], 1000)


def test_a_session_a_moment_longer_than_its_characters_has_no_piece_shorter_than_a_fade() -> None:
    config = AudioSimConfig(session_s=12.05, terrain_variation=0.5)  # characters of 12 s: 0.05 s left, under the fade
    session = audio.terrain_session("grass", config, (0.3, 1.5), np.random.default_rng(1))
    assert session.shape == (round(12.05 * RATE), 2) and np.isfinite(session).all()
