"""Weather: ITU-R P.838-3 rain attenuation against the ITU's values, LiDAR extinction, camera fog and streaks."""

from __future__ import annotations

import numpy as np
import pytest

from bev_connector.sim.weather import (
    add_rain_streaks,
    apply_fog,
    lidar_return_probability,
    linear_to_srgb_uint8,
    p838_coefficients,
    p838_k_alpha,
    rain_attenuation_db_per_km,
    rain_loss_db,
    weather_config,
)

# ITU-R Study Group 3 software validation examples (CG-3M3J-13-ValEx, rev 5.1), sheet "P.838-3 Sp.Att":
# (elevation deg, f GHz, R mm/h, tilt deg) -> (k, alpha, gamma_R dB/km).
ITU_VALIDATION = [
    (31.07699124, 14.25, 26.48052, 0.0, 0.03975488, 1.12418043, 1.58130839),
    (52.67898486, 14.25, 78.2994993, 0.0, 0.04053522, 1.10944215, 5.11503463),
    (31.07699124, 29.0, 26.48052, 0.0, 0.22106804, 0.95320005, 5.02180189),
    (22.27833468, 29.0, 50.639304, 0.0, 0.22168203, 0.95543001, 9.42430244),
    (48.24117054, 29.0, 63.62668149, 90.0, 0.21517927, 0.93116621, 10.28699163),
    (85.80459566, 29.0, 99.13558978, 90.0, 0.21737148, 0.93950825, 16.3183686),
]
# Tabulated horizontal-polarisation coefficients of the Recommendation (f GHz, k_H, alpha_H).
TABULATED_H = [
    (4.0, 0.0001071, 1.6009),
    (12.0, 0.02386, 1.1825),
    (20.0, 0.09164, 1.0568),
    (30.0, 0.2403, 0.9485),
]


@pytest.mark.parametrize("elevation, f_ghz, rate, tilt, k, alpha, gamma", ITU_VALIDATION)
def test_p838_matches_itu_validation_examples(elevation, f_ghz, rate, tilt, k, alpha, gamma):
    k_ours, alpha_ours = p838_k_alpha(f_ghz * 1e9, tilt, elevation)
    assert k_ours == pytest.approx(k, rel=1e-6) and alpha_ours == pytest.approx(alpha, abs=1e-6)
    assert rain_attenuation_db_per_km(f_ghz * 1e9, rate, tilt, elevation) == pytest.approx(gamma, rel=1e-6)


@pytest.mark.parametrize("f_ghz, k_h, alpha_h", TABULATED_H)
def test_p838_matches_tabulated_coefficients(f_ghz, k_h, alpha_h):
    k_ours, alpha_ours, _, _ = p838_coefficients(f_ghz * 1e9)
    assert k_ours == pytest.approx(k_h, rel=1e-3) and alpha_ours == pytest.approx(alpha_h, abs=1e-4)


def test_rain_loss_at_28_ghz():
    # heavy rain at 28 GHz: about 4 dB/km; vertical polarisation attenuates less than horizontal
    h = rain_attenuation_db_per_km(28e9, 25.0, "horizontal")
    v = rain_attenuation_db_per_km(28e9, 25.0, "vertical")
    assert 3.0 < v < h < 5.0
    k_h, alpha_h, k_v, alpha_v = p838_coefficients(28e9)
    assert h == pytest.approx(k_h * 25.0**alpha_h) and v == pytest.approx(k_v * 25.0**alpha_v)
    assert rain_loss_db(250.0, 28e9, 25.0) == pytest.approx(v * 0.25)
    np.testing.assert_allclose(rain_loss_db(np.array([0.0, 1000.0]), 28e9, 25.0), [0.0, v])
    assert rain_loss_db(100.0, 28e9, 0.0) == 0.0
    with pytest.raises(ValueError, match="frequency_hz"):
        rain_attenuation_db_per_km(0.5e9, 10.0)
    with pytest.raises(ValueError, match="polarization"):
        rain_attenuation_db_per_km(28e9, 10.0, "diagonal")
    with pytest.raises(ValueError, match="rain_rate_mm_h"):
        rain_attenuation_db_per_km(28e9, -1.0)


def test_weather_presets_and_validation():
    assert weather_config("rain").rain_rate_mm_h == 25.0 and weather_config("noon").rain_rate_mm_h == 0.0
    assert weather_config("night").street_lamps and weather_config("night").headlights
    assert weather_config("rain", rain_rate_mm_h=5.0).rain_rate_mm_h == 5.0
    with pytest.raises(ValueError, match="weather"):
        weather_config("snow")
    with pytest.raises(ValueError, match="lidar_dropout"):
        weather_config("rain", lidar_dropout=1.5)


def test_lidar_return_probability():
    ranges = np.array([0.0, 50.0, 100.0])
    np.testing.assert_allclose(lidar_return_probability(ranges, weather_config("noon")), 1.0)
    rain = lidar_return_probability(ranges, weather_config("rain"))
    sigma = 0.21 * 25.0**0.67 / 1e3
    np.testing.assert_allclose(rain, 0.95 * np.exp(-2 * sigma * ranges))
    assert rain[2] < rain[1] < rain[0]


def test_fog_and_streaks():
    rain = weather_config("rain")
    linear = np.full((2, 4, 4, 3), 0.1, dtype=np.float32)
    depth = np.array([0.0, 1.0, 50.0, 1e4], dtype=np.float32)[None, None, :].repeat(2, 0).repeat(4, 1)
    fogged = apply_fog(linear, depth, rain)
    fog = np.asarray(rain.fog_color)
    np.testing.assert_allclose(fogged[0, 0, 0], fog, atol=1e-6)  # sky (depth 0 = no hit) is fog
    t = np.exp(-0.02 * 50.0)
    np.testing.assert_allclose(fogged[0, 0, 2], 0.1 * t + fog * (1 - t), atol=1e-6)
    assert np.allclose(apply_fog(linear, depth, weather_config("noon")), linear)
    images = linear_to_srgb_uint8(np.full((3, 64, 64, 3), 0.05))
    a = add_rain_streaks(images, rain, np.random.default_rng(0))
    b = add_rain_streaks(images, rain, np.random.default_rng(0))
    np.testing.assert_array_equal(a, b)
    changed = (a != images).any(axis=-1).mean()
    assert a.shape == images.shape and a.dtype == np.uint8 and 0.01 < changed < 0.3
    assert (a.astype(int) >= images.astype(int)).all()  # streaks only brighten
    assert linear_to_srgb_uint8(np.array([0.0, 1.0, 2.0])).tolist() == [0, 255, 255]
