"""Wheel-microphone audio: a contact sound per terrain, driven by speed, over shared motor and wind.

gravel: dense impulsive crunching of small stones (energy mostly above 1 kHz, heavy-tailed);
grass: softer broadband swishing at the wheel's rotation rate, with occasional stalk snaps;
asphalt: low rolling noise with tread tones whose frequency follows the speed.
Shared by all terrains and varying between sessions: motor and gearbox whine following the
speed, wind rumble, microphone gain, and distractors (birdsong, voices, a clunk).
A terrain session is as varied as a drive: it cruises at speeds across the whole range with
accelerations and braking between them, and its motor (pitch and load), wind, hiss and gain
are drawn afresh every `session_change_s` seconds, so that no level or motor is heard on one
terrain only (a drive keeps one draw of each, wandering, for its whole length).

Real wheel audio overlaps more than three typical signatures (docs/audio.md): where the config
turns them on, a terrain's character strays from its typical one (stone size and moisture,
grass length and wetness, surface wear and a wet road's spray), a wheel hears patches of a
second terrain (and both terrains for `crossfade_s` at a path's edge), and there are stretches
where the contact sound falls under the motor's. They draw from a generator of their own, so
with them off the audio is the same to the bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.signal import butter, sosfilt

from keepoff_dagster.formats.sequence import TERRAINS
from keepoff_dagster.sim.config import AudioSimConfig

WHEEL_RADIUS_M = 0.165
TREAD_PITCH_M = 0.035
GRAVEL_BURSTS = 8
OUTPUT_SCALE = 0.03  # linear full-scale units per unit of model amplitude: keeps loud sessions below clipping
FADE_S = 0.1  # the ramps of a patch, a quiet stretch and a change of character


@dataclass(frozen=True)
class Character:
    """How a stretch of a terrain sounds against its typical sound (size 1, wet 0: the typical).

    size: gravel's stone size (longer, lower, sparser strikes), grass's length (a louder, brighter swish), asphalt's
    wear (louder rolling, weaker tread tones); wet, 0 to 1: gravel duller, grass snapping less and duller, a wet road's
    tyre spray above 1.5 kHz.
    """

    size: float = 1.0
    wet: float = 0.0


TYPICAL = Character()


def draw_character(rng: np.random.Generator, variation: float) -> Character:
    """A character up to `variation` from the typical: size within 2 ** +-variation, wetness up to `variation`."""
    return Character(size=float(2 ** rng.uniform(-variation, variation)), wet=float(rng.uniform(0, variation)))


def _band(signal: np.ndarray, rate: int, low: float | None, high: float | None, order: int = 4) -> np.ndarray:
    if low and high:
        sos = butter(order, [low, high], btype="bandpass", fs=rate, output="sos")
    elif low:
        sos = butter(order, low, btype="highpass", fs=rate, output="sos")
    else:
        sos = butter(order, high, btype="lowpass", fs=rate, output="sos")
    return sosfilt(sos, signal)


def _impulses(rng: np.random.Generator, rate_per_s: np.ndarray, sample_rate: int, tail: float) -> tuple[np.ndarray, np.ndarray]:
    """A sparse train of Pareto-amplitude impulses at a time-varying rate (one Bernoulli draw a sample): the samples
    that fire and their amplitudes."""
    fire = np.flatnonzero(rng.random(len(rate_per_s)) < rate_per_s / sample_rate)
    return fire, (rng.pareto(tail, len(fire)) + 1) * rng.choice([-1.0, 1.0], len(fire))


def _ring(fire: np.ndarray, amplitude: np.ndarray, kernel: np.ndarray, n: int) -> np.ndarray:
    """Each impulse of a train of `n` samples ringing with `kernel` (np.convolve's "same", centred alike).

    Written out because the train is almost all zeros: np.convolve pays `n` x the kernel, this the impulses x the kernel.
    """
    out = np.zeros(n + len(kernel))
    for k, weight in enumerate(kernel):
        out[fire + k] += amplitude * weight
    start = (len(kernel) - 1) // 2
    return out[start : start + n]


# The typical character's factors are exactly 1 (and wetness 0), so the expressions below give the typical sound's
# samples to the last bit.
def gravel(speed: np.ndarray, rate: int, rng: np.random.Generator, character: Character = TYPICAL) -> np.ndarray:
    # Each stone strikes differently: impulses are shared out among several bursts of their own length and decay.
    # Larger stones strike less often, ring longer and lower (the band moves down with the size).
    size, wet = character.size, character.wet
    crunch = np.zeros(len(speed))
    for _ in range(GRAVEL_BURSTS):
        length = int(rng.uniform(0.0015, 0.004) * size * rate)
        burst = rng.standard_normal(length) * np.exp(-np.arange(length) / (rng.uniform(0.0002, 0.0007) * size * rate))
        fire, amplitude = _impulses(rng, 1400 / size / GRAVEL_BURSTS * speed, rate, 2.2)
        crunch += _ring(fire, amplitude * speed[fire] ** 0.7, burst / np.sqrt(np.sum(burst**2)) * 2.5, len(speed))
    bed = rng.standard_normal(len(speed)) * 0.15 * speed
    return _band(crunch * (0.35 * (1 - 0.5 * wet)) + bed, rate, 900 / size, 7000 * 2 ** (-1.5 * wet) / size)


def grass(speed: np.ndarray, rate: int, rng: np.random.Generator, character: Character = TYPICAL) -> np.ndarray:
    size, wet = character.size, character.wet
    rotation = np.cumsum(speed / (2 * np.pi * WHEEL_RADIUS_M)) / rate
    top = 4000 * size**0.5 * 2 ** (-wet)
    swish = _band(rng.standard_normal(len(speed)), rate, 200, top, order=2) * (0.65 + 0.35 * np.sin(2 * np.pi * rotation * 3))
    swish *= 0.55 * size * speed**0.8
    snaps = _ring(*_impulses(rng, 3.0 * (1 - 0.8 * wet) * speed, rate, 3.0), np.ones(int(0.0008 * rate)), len(speed)) * 0.5
    return swish + _band(snaps, rate, 500, None, order=2)


def asphalt(speed: np.ndarray, rate: int, rng: np.random.Generator, character: Character = TYPICAL) -> np.ndarray:
    size, wet = character.size, character.wet
    rolling = _band(rng.standard_normal(len(speed)), rate, None, 700 * size**0.5) * (0.35 * size) * speed
    phase = 2 * np.pi * np.cumsum(speed / TREAD_PITCH_M) / rate
    tread = sum(np.sin(h * phase + rng.uniform(0, 2 * np.pi)) / h for h in range(1, 16)) * (0.12 / size) * speed
    if wet > 0:  # tyre spray off a wet road: broadband hiss above 1.5 kHz, where gravel's crunch is
        rolling = rolling + _band(rng.standard_normal(len(speed)), rate, 1500, 8000, order=2) * (0.3 * wet) * speed
    return rolling + tread


CONTACT = {"grass": grass, "gravel": gravel, "asphalt": asphalt}


def session_speed(
    rng: np.random.Generator, duration_s: float, rate: int, config: AudioSimConfig, low: float, high: float
) -> np.ndarray:
    """Cruises at speeds drawn evenly in [low, high], joined by linear accelerations and braking; one value a sample."""
    step = 0.1  # s: the profile is built at 10 Hz, then interpolated
    knots_t, knots_v, t = [0.0], [rng.uniform(low, high)], 0.0
    while t < duration_s:
        t += rng.uniform(*config.session_cruise_s)
        knots_t.append(t)
        knots_v.append(knots_v[-1])
        target = rng.uniform(low, high)
        t += abs(target - knots_v[-1]) / rng.uniform(*config.session_acceleration_mps2)
        knots_t.append(t)
        knots_v.append(target)
    coarse_t = np.arange(0.0, duration_s + step, step)
    coarse = np.interp(coarse_t, knots_t, knots_v)
    return np.interp(np.arange(int(duration_s * rate)) / rate, coarse_t, coarse)


def _amplitude(level_db: np.ndarray) -> np.ndarray:
    """The linear amplitude of levels in dB, 10 ** (dB / 20), as an exp: the same to a few units in the last place of a
    float64 (far below a 16-bit sample's step), at a third of pow's cost."""
    return np.exp(level_db * (np.log(10) / 20))


def _schedule(rng: np.random.Generator, n: int, rate: int, low: float, high: float, change_s: float) -> np.ndarray:
    """A value a sample, drawn afresh in [low, high] every `change_s` seconds and ramped over about a second."""
    draws = rng.uniform(low, high, int(n / rate / change_s) + 2)
    coarse = gaussian_filter1d(np.repeat(draws, max(1, round(change_s))).astype(np.float64), 0.5)
    return np.interp(np.arange(n) / rate, np.arange(len(coarse)), coarse)


def _drift_db(
    rng: np.random.Generator, n: int, rate: int, level_db: tuple[float, float], wander_db: float, change_s: float | None = None
) -> np.ndarray:
    """A linear gain: a level drawn in `level_db` (once, or every `change_s` s), wandering by about `wander_db`."""
    coarse = gaussian_filter1d(rng.standard_normal(n // rate + 40), 8.0)
    coarse = coarse / max(coarse.std(), 1e-9) * wander_db
    wander = np.interp(np.arange(n) / rate, np.arange(len(coarse)), coarse)
    if change_s is None:
        return _amplitude(wander + rng.uniform(*level_db))
    return _amplitude(wander + _schedule(rng, n, rate, *level_db, change_s))


def shared_sounds(
    speed: np.ndarray, rate: int, config: AudioSimConfig, rng: np.random.Generator, change_s: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(motor [n], noise [n, 2]): the motor is heard by both microphones; wind partly, hiss not at all, shared.

    With `change_s`, the motor's idle pitch, its pitch per m/s and every level are redrawn that often.
    """
    n = len(speed)
    if change_s is None:
        fundamental = rng.uniform(90, 160) + rng.uniform(250, 500) * speed
    else:
        fundamental = _schedule(rng, n, rate, 90, 160, change_s) + _schedule(rng, n, rate, 250, 500, change_s) * speed
    phase = 2 * np.pi * np.cumsum(fundamental) / rate
    weights = rng.uniform(0.2, 1.0, 8) / np.arange(1, 9) ** 0.7
    motor = sum(w * np.sin((h + 1) * phase + rng.uniform(0, 2 * np.pi)) for h, w in enumerate(weights))
    gear = 0.3 * np.sin(rng.uniform(2.8, 3.6) * phase)
    motor = (
        (motor + gear) * 0.08 * (0.5 + speed) * _drift_db(rng, n, rate, config.motor_level_db, config.level_wander_db, change_s)
    )
    gust = 0.4 + gaussian_filter1d(np.abs(rng.standard_normal(n // 4410 + 2)), 3.0)
    gust = np.interp(np.arange(n), np.arange(len(gust)) * 4410, gust)
    common = _band(rng.standard_normal(n), rate, None, 180)
    wind = np.stack([0.75 * common + 0.45 * _band(rng.standard_normal(n), rate, None, 180) for _ in range(2)], axis=1)
    wind *= (gust * 0.8 * _drift_db(rng, n, rate, config.wind_level_db, config.level_wander_db, change_s))[:, None]
    hiss = (
        rng.standard_normal((n, 2))
        * 0.02
        * _drift_db(rng, n, rate, config.hiss_level_db, config.level_wander_db, change_s)[:, None]
    )
    return motor, wind + hiss


def distractors(n: int, rate: int, config: AudioSimConfig, rng: np.random.Generator) -> np.ndarray:
    """Birdsong, voices and clunks at random times, heard by both microphones: [n, 2]."""
    out = np.zeros((n, 2))
    for _ in range(rng.poisson(config.distractors_per_min * n / rate / 60)):
        kind = rng.choice(["bird", "voice", "clunk"])
        start = int(rng.integers(0, n))
        if kind == "bird":
            pieces = []
            for _ in range(rng.integers(4, 14)):
                m = int(rng.uniform(0.05, 0.15) * rate)
                f = np.linspace(rng.uniform(2000, 5000), rng.uniform(3000, 7000), m)
                pieces += [np.sin(2 * np.pi * np.cumsum(f) / rate) * np.hanning(m), np.zeros(int(rng.uniform(0.03, 0.12) * rate))]
            sound = np.concatenate(pieces) * rng.uniform(0.05, 0.4)
        elif kind == "voice":
            m = int(rng.uniform(0.8, 2.0) * rate)
            pitch = rng.uniform(100, 220) * (1 + 0.1 * np.sin(np.linspace(0, rng.uniform(3, 9), m)))
            buzz = np.sign(np.sin(2 * np.pi * np.cumsum(pitch) / rate))
            sound = _band(buzz, rate, 400, 2600, order=2) * np.hanning(m) * rng.uniform(0.05, 0.3)
        else:
            m = int(0.25 * rate)
            sound = np.sin(2 * np.pi * rng.uniform(60, 150) * np.arange(m) / rate) * np.exp(-np.arange(m) / (0.05 * rate))
            sound *= rng.uniform(0.3, 1.5)
        end = min(n, start + len(sound))
        out[start:end] += (sound[: end - start] * rng.uniform(0.6, 1.0, (2, 1))).T
    return out


def mix(
    contact: np.ndarray,
    speed: np.ndarray,
    rate: int,
    config: AudioSimConfig,
    rng: np.random.Generator,
    change_s: float | None = None,
) -> np.ndarray:
    """Contact sounds [n, 2] (one a wheel) plus shared sounds, with a gain (drawn once, or every `change_s` s): float32 [n, 2]."""
    motor, noise = shared_sounds(speed, rate, config, rng, change_s)
    if change_s is None:
        gain = _amplitude(rng.uniform(-config.gain_db, config.gain_db) + rng.normal(0, 0.5, 2))[None, :]
    else:
        common = _schedule(rng, len(speed), rate, -config.gain_db, config.gain_db, change_s)
        gain = _amplitude(common[:, None] + rng.normal(0, 0.5, 2)[None, :])
    signal = (contact + motor[:, None] + noise + distractors(len(speed), rate, config, rng)) * gain
    return (signal * OUTPUT_SCALE).astype(np.float32)


def _stretches(rng: np.random.Generator, n: int, rate: float, share: float, seconds: tuple[float, float]) -> list:
    """Stretches covering about `share` of `n` samples at random places, each lasting `seconds` (drawn): a (start,
    window) pair each, the window rising and falling over FADE_S."""
    count = rng.poisson(share * n / rate / np.mean(seconds))
    ramp = max(int(FADE_S * rate), 1)
    out = []
    for start, length in zip(rng.integers(0, n, count), rng.uniform(*seconds, count) * rate, strict=True):
        window = np.ones(max(int(length), 2 * ramp))
        window[:ramp] = window[-ramp:][::-1] = 0.5 - 0.5 * np.cos(np.pi * (np.arange(ramp) + 0.5) / ramp)
        out.append((int(start), window[: n - int(start)]))
    return out


def _characterful(
    terrain: str, speed: np.ndarray, rate: int, rng: np.random.Generator, variation: float, change_s: float | None
) -> np.ndarray:
    """One wheel's sound of `terrain`, its character drawn once (a drive) or afresh every `change_s` s (a session),
    crossfading over FADE_S between characters."""
    n = len(speed)
    if change_s is None or n <= change_s * rate:
        return CONTACT[terrain](speed, rate, rng, draw_character(rng, variation))
    step, fade = int(change_s * rate), int(FADE_S * rate)
    starts = range(0, n - fade, step)  # a last piece shorter than the fade goes to the one before
    out = np.zeros(n)
    for start in starts:
        stop = n if start == starts[-1] else start + step + fade
        piece = CONTACT[terrain](speed[start:stop], rate, rng, draw_character(rng, variation))
        if start:
            piece[:fade] *= np.linspace(0, 1, fade)
        if stop < n:
            piece[-fade:] *= np.linspace(1, 0, fade)
        out[start:stop] += piece
    return out


def _rms(sound: np.ndarray) -> float:
    return float(np.sqrt(np.mean(sound**2))) + 1e-12


def _patched(
    contact: np.ndarray, terrain: str, speed: np.ndarray, config: AudioSimConfig, rng: np.random.Generator
) -> np.ndarray:
    """A session wheel's sound with patches of another terrain beneath it (at `patch_weight` of its level)."""
    rate = config.sample_rate
    others = [t for t in TERRAINS if t != terrain]
    for start, window in _stretches(rng, len(contact), rate, config.patch_share, config.patch_s):
        stop = start + len(window)
        other = _characterful(str(rng.choice(others)), speed[start:stop], rate, rng, config.terrain_variation, None)
        weight = rng.uniform(*config.patch_weight) * window
        level = _rms(contact[start:stop]) / _rms(other)
        contact[start:stop] = contact[start:stop] * (1 - weight) + other * (weight * level)
    return contact


def _quiet_gain(rng: np.random.Generator, n: int, rate: float, config: AudioSimConfig) -> np.ndarray:
    """A gain [n] on one wheel's contact sound: 1, but `quiet_db` down in stretches covering `quiet_share`."""
    gain = np.ones(n)
    for start, window in _stretches(rng, n, rate, config.quiet_share, config.quiet_s):
        depth = (1 - _amplitude(rng.uniform(*config.quiet_db))) * window
        gain[start : start + len(window)] = np.minimum(gain[start : start + len(window)], 1 - depth)
    return gain


def overlapping(config: AudioSimConfig) -> bool:
    """Whether the config turns on any of the sounds that make terrains overlap."""
    return bool(config.terrain_variation or config.patch_share or config.quiet_share)


def terrain_session(
    terrain: str, config: AudioSimConfig, speed_range: tuple[float, float], rng: np.random.Generator
) -> np.ndarray:
    """Minutes of one terrain: a two-channel session for the classifier's training audio."""
    rate = config.sample_rate
    speed = session_speed(rng, config.session_s, rate, config, *speed_range)
    if not overlapping(config):
        contact = np.stack([CONTACT[terrain](speed, rate, rng) for _ in range(2)], axis=1)
        return mix(contact, speed, rate, config, rng, config.session_change_s)
    variety = rng.spawn(1)[0]  # the overlapping sounds' own stream (spawning leaves rng's draws as they were)
    contact = np.stack(
        [
            _patched(
                _characterful(terrain, speed, rate, variety, config.terrain_variation, config.character_change_s),
                terrain,
                speed,
                config,
                variety,
            )
            * _quiet_gain(variety, len(speed), rate, config)  # as a drive's wheel: quiet stretches over the patches
            for _ in range(2)
        ],
        axis=1,
    )
    return mix(contact, speed, rate, config, rng, config.session_change_s)


def _patches(n: int, code_step_s: float, config: AudioSimConfig, rng: np.random.Generator) -> np.ndarray:
    """[n, terrains] on the coarse grid: the level, against the wheel's own, at which it hears a patch of each terrain."""
    patches = np.zeros((n, len(TERRAINS)))
    for start, window in _stretches(rng, n, 1 / code_step_s, config.patch_share, config.patch_s):
        column = patches[start : start + len(window), int(rng.integers(len(TERRAINS)))]
        column[:] = np.maximum(column, rng.uniform(*config.patch_weight) * window)
    return patches


def traversal(
    terrain_codes: np.ndarray, code_step_s: float, speed: np.ndarray, config: AudioSimConfig, rng: np.random.Generator
) -> np.ndarray:
    """A drive's audio: each wheel's sound follows the terrain under it.

    terrain_codes [m, 2]: codes into TERRAINS every `code_step_s` seconds, one column a wheel;
    the change between terrains (a path's edge) is a crossfade of `crossfade_s`, computed on that coarse grid.
    With the overlapping sounds on, each terrain keeps one character a drive, heard by both wheels.
    """
    rate = config.sample_rate
    contact = np.zeros((len(speed), 2))
    t_codes = np.arange(len(terrain_codes)) * code_step_s
    t_samples = np.arange(len(speed)) / rate
    sigma = max(config.crossfade_s / 2 / code_step_s, 0.5)
    variety = rng.spawn(1)[0] if overlapping(config) else None  # the overlapping sounds' own stream
    characters = {name: draw_character(variety, config.terrain_variation) for name in TERRAINS} if variety else {}
    for channel in range(2):
        weights = [
            gaussian_filter1d((terrain_codes[:, channel] == code).astype(np.float64), sigma) for code in range(len(TERRAINS))
        ]
        patches = _patches(len(terrain_codes), code_step_s, config, variety) if variety else np.zeros((1, len(TERRAINS)))
        heard = [code for code in range(len(TERRAINS)) if max(weights[code].max(), patches[:, code].max()) > 1e-4]
        sounds = {code: CONTACT[TERRAINS[code]](speed, rate, rng, characters.get(TERRAINS[code], TYPICAL)) for code in heard}
        for code, sound in sounds.items():
            if weights[code].max() > 1e-4:
                contact[:, channel] += np.interp(t_samples, t_codes, weights[code]) * sound
        if variety:  # a patch is heard beneath the wheel's own terrain, at its share of that terrain's level
            level = {code: _rms(sound) for code, sound in sounds.items()}
            own_level = sum(np.interp(t_samples, t_codes, weights[code]) * level[code] for code in heard)
            patch = sum(np.interp(t_samples, t_codes, patches[:, code]) for code in heard)
            contact[:, channel] *= 1 - patch
            for code in heard:
                if patches[:, code].max() > 1e-4:
                    contact[:, channel] += (
                        np.interp(t_samples, t_codes, patches[:, code]) * own_level / level[code] * sounds[code]
                    )
            contact[:, channel] *= _quiet_gain(variety, len(speed), rate, config)
    return mix(contact, speed, rate, config, rng)
