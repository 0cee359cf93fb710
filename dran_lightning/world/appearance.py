"""Appearance conditions of a rendered view: illumination, colour shift, exposure, sensor effects.

A condition is a frozen `Appearance`; `appearance(name, rng)` gives the presets (optionally
jittered per view): ``day``, ``overcast``, ``dusk``, ``night``, ``winter``, ``autumn``,
``overexposed``, ``underexposed``. ``season`` is an alias of ``winter`` and ``exposure`` of
``underexposed``. `photographic` adds the variation of real cameras on top of a condition
(auto-exposure error, white balance, ISO noise, defocus, vignetting, JPEG compression).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class Appearance:
    """Rendering condition. Colours are linear RGB multipliers; angles in degrees.

    ambient: sky light on every surface; sun: directional light strength at (sun_azimuth,
    sun_elevation); lamps: scale of the scene's point lights; emission: scale of lit windows/signs;
    sky_top/sky_horizon: sky colours; tint: per-channel gain; saturation: 1 keeps colours, 0 grey;
    snow: fraction of upward-facing surfaces covered by snow; exposure: global gain; gamma: output
    power; noise_std: read noise; shot_noise: photon noise scale; blur_sigma: Gaussian blur (px);
    vignetting: relative darkening at the image corners; jpeg_quality: JPEG compression quality
    (1-100; 0 = none).
    """

    name: str
    ambient: float = 0.55
    sun: float = 0.6
    sun_azimuth: float = 35.0
    sun_elevation: float = 40.0
    lamps: float = 0.0
    emission: float = 0.0
    sky_top: tuple[float, float, float] = (0.35, 0.55, 0.9)
    sky_horizon: tuple[float, float, float] = (0.75, 0.85, 0.95)
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    saturation: float = 1.0
    snow: float = 0.0
    exposure: float = 1.0
    gamma: float = 1.0
    noise_std: float = 0.004
    shot_noise: float = 0.0
    blur_sigma: float = 0.0
    vignetting: float = 0.0
    jpeg_quality: int = 0

    @property
    def sun_direction(self) -> np.ndarray:
        """Unit vector towards the sun in the world frame (z up), (3,)."""
        az, el = np.radians(self.sun_azimuth), np.radians(self.sun_elevation)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], np.float32)


PRESETS: dict[str, Appearance] = {
    "day": Appearance("day"),
    "overcast": Appearance(
        "overcast",
        ambient=0.8,
        sun=0.05,
        sky_top=(0.7, 0.72, 0.75),
        sky_horizon=(0.8, 0.8, 0.82),
        saturation=0.8,
    ),
    "dusk": Appearance(
        "dusk",
        ambient=0.25,
        sun=0.35,
        sun_elevation=6.0,
        lamps=0.3,
        emission=0.4,
        sky_top=(0.2, 0.2, 0.45),
        sky_horizon=(0.9, 0.5, 0.3),
        tint=(1.1, 0.9, 0.8),
        noise_std=0.01,
        shot_noise=0.01,
    ),
    "night": Appearance(
        "night",
        ambient=0.03,
        sun=0.0,
        lamps=1.0,
        emission=1.0,
        sky_top=(0.01, 0.012, 0.03),
        sky_horizon=(0.04, 0.035, 0.05),
        tint=(1.0, 0.92, 0.8),
        saturation=0.8,
        gamma=0.8,
        noise_std=0.02,
        shot_noise=0.02,
        blur_sigma=0.8,
    ),
    "winter": Appearance(
        "winter",
        ambient=0.7,
        sun=0.3,
        sun_elevation=18.0,
        sky_top=(0.65, 0.7, 0.8),
        sky_horizon=(0.85, 0.87, 0.9),
        tint=(0.9, 0.97, 1.1),
        saturation=0.6,
        snow=0.6,
    ),
    "autumn": Appearance(
        "autumn", ambient=0.5, sun=0.5, sun_elevation=25.0, tint=(1.15, 0.95, 0.75), saturation=1.2
    ),
    "overexposed": Appearance("overexposed", exposure=1.7, noise_std=0.006),
    "underexposed": Appearance("underexposed", exposure=0.35, noise_std=0.01, shot_noise=0.01),
}
ALIASES = {"season": "winter", "exposure": "underexposed"}
CONDITIONS = tuple(PRESETS) + tuple(ALIASES)


def appearance(name: str, rng: np.random.Generator | None = None) -> Appearance:
    """The preset ``name`` (see `CONDITIONS`); with ``rng``, jittered (sun, exposure, tint)."""
    key = ALIASES.get(name, name)
    if key not in PRESETS:
        raise ValueError(f"appearance condition must be one of {CONDITIONS}, got {name!r}")
    preset = PRESETS[key]
    if rng is None:
        return preset
    tint = tuple(float(c) for c in np.asarray(preset.tint) * rng.uniform(0.95, 1.05, 3))
    return replace(
        preset,
        sun_azimuth=preset.sun_azimuth + float(rng.uniform(-40.0, 40.0)),
        sun_elevation=float(np.clip(preset.sun_elevation + rng.uniform(-10.0, 10.0), 3.0, 80.0)),
        exposure=preset.exposure * float(rng.uniform(0.85, 1.15)),
        tint=tint,
    )


def photographic(look: Appearance, rng: np.random.Generator) -> Appearance:
    """``look`` as a real camera might record it, drawn from ``rng``: exposure off by a factor
    exp(N(0, 0.3)) in [0.5, 2]; white balance off along the colour temperature (red and blue gains
    exp(+-u), u ~ U(-0.15, 0.15)) and the green-magenta axis; an ISO factor k ~ logU(0.5, 4) that
    adds 0.01 k shot and 0.002 k read noise; defocus blur of 0.3-1.2 px in half of the views;
    vignetting up to 0.35; JPEG compression at quality 35-95 in 80 % of the views."""
    u = rng.uniform(-0.15, 0.15)
    balance = np.exp([u, rng.normal(0.0, 0.03), -u])
    k = float(np.exp(rng.uniform(np.log(0.5), np.log(4.0))))
    blur = float(rng.uniform(0.3, 1.2)) if rng.random() < 0.5 else 0.0
    quality = int(rng.integers(35, 96)) if rng.random() < 0.8 else 0
    return replace(
        look,
        exposure=look.exposure * float(np.clip(np.exp(rng.normal(0.0, 0.3)), 0.5, 2.0)),
        tint=tuple(float(c) for c in np.asarray(look.tint) * balance),
        shot_noise=look.shot_noise + 0.01 * k,
        noise_std=look.noise_std + 0.002 * k,
        blur_sigma=max(look.blur_sigma, blur),
        vignetting=float(rng.uniform(0.0, 0.35)),
        jpeg_quality=quality,
    )
