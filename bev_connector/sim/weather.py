"""Weather and time of day (`noon`, `night`, `rain`) and what each does to the cameras, the LiDAR and the radio.

One `WeatherConfig` per condition (`weather_config(name)`), with documented defaults:

- cameras: sky radiance and sun (noon), street lamps and headlight spots (night, placed by `cameras.CameraRig`),
  fog from the depth map and rain streaks drawn after rendering (rain: `apply_fog`, `add_rain_streaks`);
- LiDAR: extra range noise, random dropouts and a range-dependent loss from the two-way extinction of the laser
  in rain (used by `lidar.cast_lidar`);
- radio: specific attenuation of rain at the carrier, ITU-R P.838-3 (`rain_attenuation_db_per_km`), and the loss
  of a path of a given length (`rain_loss_db`), added to the ray-traced path loss by the radio code.

Everything here is numpy; nothing imports Mitsuba.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

WEATHERS = ("noon", "night", "rain")


@dataclass(frozen=True)
class WeatherConfig:
    """What one weather / time-of-day condition does to every sensor.

    Attributes:
        name: `noon`, `night` or `rain`.
        sky_radiance: linear RGB radiance of the uniform sky (environment light).
        sun_irradiance: linear RGB irradiance of the directional sun; all zeros = no sun.
        sun_direction: direction the sunlight travels (world frame, need not be normalised).
        street_lamps: place point lights along the streets (night).
        lamp_intensity: linear RGB radiant intensity of one street lamp (W/sr-like renderer units).
        lamp_height_m: height of the lamps above the ground.
        lamp_spacing_m: spacing of the lamp grid over the town (lamps inside buildings are left out).
        headlights: a forward spot light on the front of every vehicle (night).
        headlight_intensity: linear RGB intensity of one headlight spot.
        exposure: multiplies the rendered linear radiance before the sRGB curve (night images are darker).
        fog_density_per_m: extinction coefficient of the camera fog; `exp(-density * depth)` of the surface is
            kept (0 = no fog). 0.02 /m gives a meteorological visibility of about 150 m.
        fog_color: linear RGB in [0, 1] the fog fades to.
        rain_streaks: number of rain streaks drawn per 128 x 128 pixels (scaled with the image area).
        streak_length_px: streak length in pixels for a 128-pixel-high image (scaled with the height).
        streak_brightness: added brightness (0..1) at the centre of a streak.
        rain_rate_mm_h: rain rate for the radio attenuation and the LiDAR extinction (0 = dry).
        lidar_range_noise_m: extra Gaussian range noise (std, metres) added to the LiDAR's own noise.
        lidar_dropout: probability that a return is lost regardless of range (drops, splashes).
        lidar_intensity_scale: wet surfaces reflect less back to the sensor.
    """

    name: str
    sky_radiance: tuple[float, float, float] = (0.55, 0.65, 0.85)
    sun_irradiance: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sun_direction: tuple[float, float, float] = (-0.3, -0.4, -0.85)
    street_lamps: bool = False
    lamp_intensity: tuple[float, float, float] = (60.0, 50.0, 30.0)
    lamp_height_m: float = 6.0
    lamp_spacing_m: float = 30.0
    headlights: bool = False
    headlight_intensity: tuple[float, float, float] = (40.0, 40.0, 35.0)
    exposure: float = 1.0
    fog_density_per_m: float = 0.0
    fog_color: tuple[float, float, float] = (0.6, 0.62, 0.65)
    rain_streaks: int = 0
    streak_length_px: int = 9
    streak_brightness: float = 0.25
    rain_rate_mm_h: float = 0.0
    lidar_range_noise_m: float = 0.0
    lidar_dropout: float = 0.0
    lidar_intensity_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.name not in WEATHERS:
            raise ValueError(f"WeatherConfig.name must be one of {WEATHERS}, got {self.name!r}")
        for name in ("fog_density_per_m", "rain_rate_mm_h", "lidar_range_noise_m", "exposure"):
            if getattr(self, name) < 0:
                raise ValueError(f"WeatherConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.lidar_dropout < 1.0:
            raise ValueError(f"WeatherConfig.lidar_dropout must be in [0, 1), got {self.lidar_dropout}")
        if self.rain_streaks < 0:
            raise ValueError(f"WeatherConfig.rain_streaks must be >= 0, got {self.rain_streaks}")


def weather_config(name: str, **overrides: object) -> WeatherConfig:
    """The default configuration of a condition, with optional field overrides.

    Defaults: `noon` = blue sky + sun; `night` = dim sky, street lamps every 30 m, headlights, exposure x2;
    `rain` = overcast sky, 25 mm/h (heavy rain), camera fog 0.02 /m, streaks, LiDAR +3 cm noise and 5 % dropouts.
    """
    presets: dict[str, dict[str, object]] = {
        "noon": {"sky_radiance": (0.55, 0.65, 0.85), "sun_irradiance": (2.2, 2.0, 1.8)},
        "night": {
            "sky_radiance": (0.004, 0.005, 0.012),
            "street_lamps": True,
            "headlights": True,
            "exposure": 2.0,
        },
        "rain": {
            "sky_radiance": (0.45, 0.47, 0.5),
            "fog_density_per_m": 0.02,
            "rain_streaks": 60,
            "rain_rate_mm_h": 25.0,
            "lidar_range_noise_m": 0.03,
            "lidar_dropout": 0.05,
            "lidar_intensity_scale": 0.7,
        },
    }
    if name not in presets:
        raise ValueError(f"weather must be one of {WEATHERS}, got {name!r}")
    return WeatherConfig(name=name, **{**presets[name], **overrides})  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------------------
# Radio: ITU-R P.838-3, specific attenuation model for rain. Coefficients of Tables 1-4 of the Recommendation:
# log10 k = sum_j a_j exp(-((log10 f - b_j) / c_j)^2) + m_k log10 f + c_k, alpha likewise without the log.
# ---------------------------------------------------------------------------------------------------------
_P838_K_H = ([-5.33980, -0.35351, -0.23789, -0.94158], [-0.10008, 1.26970, 0.86036, 0.64552],
             [1.13098, 0.45400, 0.15354, 0.16817], -0.18961, 0.71147)  # fmt: skip
_P838_K_V = ([-3.80595, -3.44965, -0.39902, 0.50167], [0.56934, -0.22911, 0.73042, 1.07319],
             [0.81061, 0.51059, 0.11899, 0.27195], -0.16398, 0.63297)  # fmt: skip
_P838_ALPHA_H = ([-0.14318, 0.29591, 0.32177, -5.37610, 16.1721], [1.82442, 0.77564, 0.63773, -0.96230, -3.29980],
                 [-0.55187, 0.19822, 0.13164, 1.47828, 3.43990], 0.67849, -1.95537)  # fmt: skip
_P838_ALPHA_V = ([-0.07771, 0.56727, -0.20238, -48.2991, 48.5833], [2.33840, 0.95545, 1.14520, 0.791669, 0.791459],
                 [-0.76284, 0.54039, 0.26809, 0.116226, 0.116479], -0.053739, 0.83433)  # fmt: skip

_POLARIZATION_TILT_DEG = {"horizontal": 0.0, "vertical": 90.0, "circular": 45.0}


def _p838_regression(coefficients: tuple, log_f: float) -> float:
    a, b, c, m, offset = coefficients
    gauss = sum(a_j * math.exp(-(((log_f - b_j) / c_j) ** 2)) for a_j, b_j, c_j in zip(a, b, c, strict=True))
    return gauss + m * log_f + offset


def p838_coefficients(frequency_hz: float) -> tuple[float, float, float, float]:
    """`(k_H, alpha_H, k_V, alpha_V)` of ITU-R P.838-3 at `frequency_hz` (valid 1 GHz .. 1000 GHz)."""
    frequency_ghz = float(frequency_hz) / 1e9
    if not 1.0 <= frequency_ghz <= 1000.0:
        raise ValueError(f"frequency_hz must be within 1e9 .. 1e12 (ITU-R P.838-3), got {frequency_hz}")
    log_f = math.log10(frequency_ghz)
    k_h = 10.0 ** _p838_regression(_P838_K_H, log_f)
    k_v = 10.0 ** _p838_regression(_P838_K_V, log_f)
    return k_h, _p838_regression(_P838_ALPHA_H, log_f), k_v, _p838_regression(_P838_ALPHA_V, log_f)


def p838_k_alpha(
    frequency_hz: float, polarization: str | float = "vertical", elevation_deg: float = 0.0
) -> tuple[float, float]:
    """Combined `(k, alpha)` of ITU-R P.838-3 eqs. (4)-(5) for a polarisation tilt and a path elevation.

    Args:
        frequency_hz: carrier frequency.
        polarization: `horizontal`, `vertical`, `circular`, or the tilt angle tau in degrees relative to the
            horizontal (0 horizontal, 90 vertical, 45 circular).
        elevation_deg: path elevation angle theta (0 for a terrestrial link).
    """
    if isinstance(polarization, str):
        if polarization not in _POLARIZATION_TILT_DEG:
            raise ValueError(
                f"polarization must be one of {sorted(_POLARIZATION_TILT_DEG)} or a tilt angle in degrees, "
                f"got {polarization!r}"
            )
        tilt_deg = _POLARIZATION_TILT_DEG[polarization]
    else:
        tilt_deg = float(polarization)
    k_h, alpha_h, k_v, alpha_v = p838_coefficients(frequency_hz)
    mix = math.cos(math.radians(elevation_deg)) ** 2 * math.cos(math.radians(2.0 * tilt_deg))
    k = (k_h + k_v + (k_h - k_v) * mix) / 2.0
    alpha = (k_h * alpha_h + k_v * alpha_v + (k_h * alpha_h - k_v * alpha_v) * mix) / (2.0 * k)
    return k, alpha


def rain_attenuation_db_per_km(
    frequency_hz: float,
    rain_rate_mm_h: float,
    polarization: str | float = "vertical",
    elevation_deg: float = 0.0,
) -> float:
    """Specific attenuation of rain `gamma_R = k R^alpha` in dB/km (ITU-R P.838-3).

    Args:
        frequency_hz: carrier (1e9 .. 1e12 Hz).
        rain_rate_mm_h: rain rate R in mm/h (>= 0; 25 mm/h is heavy rain).
        polarization: see `p838_k_alpha`.
        elevation_deg: path elevation angle.
    """
    if rain_rate_mm_h < 0:
        raise ValueError(f"rain_rate_mm_h must be >= 0, got {rain_rate_mm_h}")
    if rain_rate_mm_h == 0:
        return 0.0
    k, alpha = p838_k_alpha(frequency_hz, polarization, elevation_deg)
    return k * rain_rate_mm_h**alpha


def rain_loss_db(
    distance_m: float | np.ndarray,
    frequency_hz: float,
    rain_rate_mm_h: float,
    polarization: str | float = "vertical",
    elevation_deg: float = 0.0,
) -> float | np.ndarray:
    """Rain loss (dB, >= 0) of a path of length `distance_m` fully inside uniform rain.

    For a multipath channel, apply it per path with the path's length (`c * delay`). Shape follows `distance_m`.
    """
    distance = np.asarray(distance_m, dtype=np.float64)
    if np.any(distance < 0):
        raise ValueError("distance_m must be >= 0")
    loss = (
        rain_attenuation_db_per_km(frequency_hz, rain_rate_mm_h, polarization, elevation_deg) * distance / 1e3
    )
    return float(loss) if loss.ndim == 0 else loss


# ---------------------------------------------------------------------------------------------------------
# LiDAR in rain
# ---------------------------------------------------------------------------------------------------------


def lidar_rain_extinction_per_m(rain_rate_mm_h: float) -> float:
    """Extinction coefficient of a near-infrared (905 nm) laser in rain, per metre.

    Empirical power law `sigma = 0.21 R^0.67` 1/km (R in mm/h), the form used for NIR LiDAR and FSO links in rain;
    at 25 mm/h: 1.8 /km, i.e. 16 % of the returns lost at 50 m by two-way extinction.
    """
    if rain_rate_mm_h <= 0:
        return 0.0
    return 0.21 * rain_rate_mm_h**0.67 / 1e3


def lidar_return_probability(range_m: np.ndarray, weather: WeatherConfig) -> np.ndarray:
    """Probability `[N]` that a return at `range_m [N]` survives the weather (1 when dry)."""
    sigma = lidar_rain_extinction_per_m(weather.rain_rate_mm_h)
    return (1.0 - weather.lidar_dropout) * np.exp(-2.0 * sigma * np.asarray(range_m, dtype=np.float64))


# ---------------------------------------------------------------------------------------------------------
# Cameras: post-processing of rendered images
# ---------------------------------------------------------------------------------------------------------


def linear_to_srgb_uint8(linear: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """Linear RGB `[..., 3]` float -> sRGB uint8 `[..., 3]` (clipped)."""
    x = np.clip(np.asarray(linear, dtype=np.float32) * exposure, 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)
    return np.round(srgb * 255.0).astype(np.uint8)


def apply_fog(linear: np.ndarray, depth_m: np.ndarray, weather: WeatherConfig) -> np.ndarray:
    """Blend linear RGB `[..., H, W, 3]` towards the fog colour by `exp(-density * depth)`.

    `depth_m [..., H, W]` is the distance to the first surface; 0 or inf (sky) counts as infinitely far.
    """
    if weather.fog_density_per_m <= 0:
        return linear
    depth = np.where((depth_m > 0) & np.isfinite(depth_m), depth_m, np.inf)
    transmittance = np.exp(-weather.fog_density_per_m * depth)[..., None].astype(np.float32)
    fog = np.asarray(weather.fog_color, dtype=np.float32)
    return linear * transmittance + fog * (1.0 - transmittance)


def add_rain_streaks(images: np.ndarray, weather: WeatherConfig, rng: np.random.Generator) -> np.ndarray:
    """Draw slanted bright rain streaks into uint8 images `[..., H, W, 3]` (a new array; ~1 ms for 18 views).

    Streaks are short anti-aliased-free line segments, slanted by up to 15 degrees, brighter at their centre.
    """
    if weather.rain_streaks <= 0:
        return images
    out = images.astype(np.float32)
    *lead, height, width, _ = out.shape
    flat = out.reshape(-1, height, width, 3)
    count = max(1, int(round(weather.rain_streaks * height * width / (128 * 128))))
    length = max(2, int(round(weather.streak_length_px * height / 128)))
    steps = np.arange(length, dtype=np.float32)
    profile = weather.streak_brightness * 255.0 * np.sin(np.pi * (steps + 0.5) / length)
    for view in flat:
        x0 = rng.uniform(0, width, count).astype(np.float32)
        y0 = rng.uniform(-length, height, count).astype(np.float32)
        slant = np.tan(np.radians(rng.uniform(-15.0, 15.0, count))).astype(np.float32)
        ys = np.round(y0[:, None] + steps[None, :]).astype(np.int64)
        xs = np.round(x0[:, None] + slant[:, None] * steps[None, :]).astype(np.int64)
        inside = (ys >= 0) & (ys < height) & (xs >= 0) & (xs < width)
        add = np.broadcast_to(profile, ys.shape)[inside]
        np.add.at(view, (ys[inside], xs[inside]), add[:, None])
    return np.clip(flat, 0, 255).astype(np.uint8).reshape(*lead, height, width, 3)
