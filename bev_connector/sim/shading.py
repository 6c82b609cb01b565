"""The camera renderer's integrator: direct lighting of diffuse boxes by sky, sun and point / spot lights.

Mitsuba's `path` integrator picks one light per sample; with a sky and a sun that leaves heavy salt-and-pepper
noise at 8 samples per pixel on 128-pixel views (RMSE 0.04 against 256 spp). Our scenes are diffuse boxes under a
uniform sky, so the sky and the sun are evaluated in closed form instead of being sampled:

- sky: a uniform sky of radiance `L` over the upper hemisphere gives a diffuse surface of albedo `a` with normal
  `n` the outgoing radiance `a * L * (1 + n_z) / 2` (unoccluded; `sky_occlusion` darkens it for streets);
- sun: `a / pi * E * max(0, n . l)` times one shadow ray (`ray_test`) towards the sun;
- street lamps (isotropic points) and headlights (spots: full intensity inside `HEADLIGHT_BEAM_DEG`, fading to 0
  at `HEADLIGHT_CUTOFF_DEG`): summed in closed form over all of them, `a / pi * I(theta) * max(0, n . l) / d^2`,
  WITHOUT shadow rays (sampling one of ~60 lights per sample, as Mitsuba does, left the night views as noisy as
  the path tracer; lamp light passing through a building is the price).

Every sample costs one camera ray plus one shadow ray towards the sun; the only noise left is anti-aliasing.
Rays that miss show the sky. Headlight positions and directions live in Dr.Jit buffers rewritten per frame
(`set_headlights`), so the traced kernel is the same for every frame. The class is built inside the `llvm_ad_rgb`
variant (Mitsuba's Python base class depends on the active variant).
"""

from __future__ import annotations

import math

import numpy as np

from .weather import WeatherConfig

HEADLIGHT_BEAM_DEG = 20.0
HEADLIGHT_CUTOFF_DEG = 35.0


def make_direct_integrator(
    weather: WeatherConfig, lamp_positions: np.ndarray, num_headlights: int, sky_occlusion: float = 0.8
) -> object:
    """A `mitsuba.SamplingIntegrator` for `weather`; call with the rgb variant active.

    Args:
        weather: sky radiance, sun irradiance and direction, lamp and headlight intensities.
        lamp_positions: `[L, 3]` street lamps (world frame); used when `weather.street_lamps`.
        num_headlights: number of headlight spots (one per vehicle); used when `weather.headlights`.
        sky_occlusion: share of the sky dome a street-level surface sees (buildings hide the rest).

    Returns:
        The integrator; its `set_headlights(positions [M, 3], directions [M, 3])` moves the spots.
    """
    import drjit as dr
    import mitsuba as mi

    sky = [float(v) for v in weather.sky_radiance]
    sun = [float(v) for v in weather.sun_irradiance]
    direction = -np.asarray(weather.sun_direction, dtype=np.float64)
    direction = direction / np.linalg.norm(direction)
    use_sun = any(v > 0 for v in sun) and direction[2] > 0
    lamps = (
        np.asarray(lamp_positions, dtype=np.float32).reshape(-1, 3)
        if weather.street_lamps
        else np.zeros((0, 3))
    )
    heads = int(num_headlights) if weather.headlights else 0
    cos_beam = math.cos(math.radians(HEADLIGHT_BEAM_DEG))
    cos_cutoff = math.cos(math.radians(HEADLIGHT_CUTOFF_DEG))

    def point_light(si, normal, position, intensity):  # noqa: ANN001, ANN202
        to_light = position - si.p
        distance2 = dr.maximum(dr.squared_norm(to_light), 0.25)
        to_light = dr.normalize(to_light)
        return intensity * dr.maximum(dr.dot(normal, to_light), 0.0) / (math.pi * distance2), to_light

    class DirectIntegrator(mi.SamplingIntegrator):
        def __init__(self) -> None:
            super().__init__(mi.Properties())
            self.sky = mi.Color3f(*sky)
            self.ambient = mi.Color3f(*(sky_occlusion * v for v in sky))
            self.sun = mi.Color3f(*(v / math.pi for v in sun))
            self.to_sun = mi.Vector3f(*(float(v) for v in direction))
            self.lamp_intensity = mi.Color3f(*(float(v) for v in weather.lamp_intensity))
            self.head_intensity = mi.Color3f(*(float(v) for v in weather.headlight_intensity))
            self.lamps = mi.Float(lamps.reshape(-1)) if len(lamps) else None
            self.set_headlights(np.zeros((heads, 3)), np.tile([1.0, 0.0, 0.0], (heads, 1)))

        def set_headlights(self, positions: np.ndarray, directions: np.ndarray) -> None:
            """Move the `M` headlight spots: `positions [M, 3]`, unit `directions [M, 3]` (world frame)."""
            if heads == 0:
                return
            positions = np.asarray(positions, dtype=np.float32).reshape(heads, 3)
            directions = np.asarray(directions, dtype=np.float32).reshape(heads, 3)
            self.head_positions = mi.Float(positions.reshape(-1))
            self.head_directions = mi.Float(directions.reshape(-1))
            dr.eval(self.head_positions, self.head_directions)

        def sample(self, scene, sampler, ray, medium=None, active=True):  # noqa: ANN001, ANN201
            si = scene.ray_intersect(ray, active)
            valid = si.is_valid()
            albedo = si.bsdf(ray).eval_diffuse_reflectance(si, valid)
            normal = dr.select(dr.dot(si.n, ray.d) > 0, -si.n, si.n)  # face the camera
            light = self.ambient * (0.5 + 0.5 * normal.z)
            if use_sun:
                cos_sun = dr.maximum(dr.dot(normal, self.to_sun), 0.0)
                lit = valid & (cos_sun > 0)
                blocked = scene.ray_test(si.spawn_ray(self.to_sun), lit)
                light += dr.select(lit & ~blocked, self.sun * cos_sun, 0.0)
            for k in range(len(lamps)):
                position = dr.gather(mi.Point3f, self.lamps, k)
                light += point_light(si, normal, position, self.lamp_intensity)[0]
            for k in range(heads):
                position = dr.gather(mi.Point3f, self.head_positions, k)
                axis = dr.gather(mi.Vector3f, self.head_directions, k)
                term, to_light = point_light(si, normal, position, self.head_intensity)
                falloff = dr.clip((dr.dot(-to_light, axis) - cos_cutoff) / (cos_beam - cos_cutoff), 0.0, 1.0)
                light += term * falloff
            return dr.select(valid, albedo * light, self.sky), valid, []

        def aov_names(self) -> list[str]:
            return []

        def to_string(self) -> str:
            return f"DirectIntegrator[weather={weather.name}, lamps={len(lamps)}, headlights={heads}]"

    return DirectIntegrator()
