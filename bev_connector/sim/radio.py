"""Ray-traced RSU -> ego link with Sionna RT: received power, LoS flag, per-path summary, rain attenuation.

Link budget (dBm), with `a_p` the complex path coefficients of Sionna RT (they exclude the transmit power and use
isotropic, vertically polarised antennas of 0 dBi):

    P_rx = P_tx + G_tx + G_rx + 10 log10( sum_p |a_p|^2 10^(-L_rain,p / 10) )

i.e. the paths add in power (the wideband average, no small-scale fading from their phases). `G_tx` and `G_rx` are
the documented antenna gains toward the link (a sectorised RSU and a roof antenna), `L_rain,p` the ITU-R P.838-3 rain
loss over the path's length `c * tau_p` (`weather.rain_loss_db`). No valid path gives `NO_PATH_DBM` (-200 dBm).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from .weather import rain_loss_db

NO_PATH_DBM = -200.0
SPEED_OF_LIGHT = 299_792_458.0
# Sionna's InteractionType bit flags
_NONE, _SPECULAR, _DIFFUSE, _REFRACTION, _DIFFRACTION = 0, 1, 2, 4, 8
_NAMES = {
    _SPECULAR: "reflection",
    _DIFFUSE: "diffuse",
    _REFRACTION: "refraction",
    _DIFFRACTION: "diffraction",
}


@dataclass(frozen=True)
class RadioConfig:
    """Carrier, link budget and ray-tracing fidelity.

    Args:
        frequency_hz: carrier frequency (28 GHz by default; the materials must be defined there).
        tx_power_dbm: RSU transmit power. The defaults (0 dBm, 10 dBi, 0 dBi: 10 dBm EIRP, a low-power small
            cell) put the blocked link at the scenarios' 10-40 m distances around the -80 dBm availability
            threshold: measured on `small`, every LoS frame is available and about 30 % of the NLoS frames are
            (a truck's metal side or a façade reflects enough), so availability is not the same question as LoS.
        tx_gain_dbi: RSU antenna gain toward the road (added to the isotropic ray-traced channel).
        rx_gain_dbi: vehicle roof antenna gain.
        max_depth: maximum number of interactions per path.
        samples_per_src: rays shot from the RSU per solve.
        reflection, refraction, diffraction: interaction types the solver looks for (LoS is always on).
        availability_threshold_dbm: the link is available when `P_rx >= threshold`.
        polarization: antenna polarisation (`V` or `H`), also used for the rain coefficients.
        seed: the solver's sampling seed (results repeat with `deterministic=True`, which we always use).
    """

    frequency_hz: float = 28e9
    tx_power_dbm: float = 0.0
    tx_gain_dbi: float = 10.0
    rx_gain_dbi: float = 0.0
    max_depth: int = 3
    samples_per_src: int = 30_000
    reflection: bool = True
    refraction: bool = True
    diffraction: bool = True
    availability_threshold_dbm: float = -80.0
    polarization: str = "V"
    seed: int = 42

    def __post_init__(self) -> None:
        if not 1e9 <= self.frequency_hz <= 100e9:
            raise ValueError(f"radio.frequency_hz must be within 1e9 .. 1e11 Hz, got {self.frequency_hz}")
        if not isinstance(self.max_depth, int) or not 0 <= self.max_depth <= 8:
            raise ValueError(f"radio.max_depth must be an int in 0..8, got {self.max_depth!r}")
        if not isinstance(self.samples_per_src, int) or self.samples_per_src < 1000:
            raise ValueError(f"radio.samples_per_src must be an int >= 1000, got {self.samples_per_src!r}")
        if self.polarization not in ("V", "H"):
            raise ValueError(f"radio.polarization must be 'V' or 'H', got {self.polarization!r}")
        if not -200 < self.availability_threshold_dbm < 50:
            raise ValueError(
                f"radio.availability_threshold_dbm must be a power in dBm (-200, 50), got {self.availability_threshold_dbm}"
            )


@dataclass
class LinkResult:
    """The link at one frame.

    Attributes:
        rx_power_dbm: received power (NO_PATH_DBM when no path).
        los: a line-of-sight path exists.
        num_paths: valid paths.
        path_summary: JSON list of `{"type", "power_dbm", "delay_ns", "length_m"}` per path, strongest first.
        los_power_dbm: power of the LoS path alone (NO_PATH_DBM when none); used to check against free space.
    """

    rx_power_dbm: float
    los: bool
    num_paths: int
    path_summary: str
    los_power_dbm: float


def _path_type(interactions: np.ndarray) -> str:
    """Name of a path from its `[depth]` interaction flags (`los`, or e.g. `reflection+diffraction`)."""
    kinds = [_NAMES.get(int(flag), f"type{int(flag)}") for flag in interactions if flag != _NONE]
    return "+".join(kinds) if kinds else "los"


class RadioLink:
    """A Sionna RT PathSolver between one RSU transmitter and one ego receiver in an `EpisodeScene`.

    Args:
        scene: the `sionna.rt.Scene` (from `scene.build_episode_scene`).
        config: radio settings.
        tx_position: `[3]` RSU antenna position.
        rain_rate_mm_h: rain rate for the P.838 attenuation (0 when dry).
        optimize_loops: Dr.Jit's `OptimizeLoops` flag during a solve; off by default (same paths, less tracing);
            `benchmarks/bench_radio_optimize_loops.py` compares the two.
    """

    def __init__(
        self,
        scene,
        config: RadioConfig,
        tx_position: np.ndarray,
        rain_rate_mm_h: float = 0.0,
        optimize_loops: bool = False,
    ):
        import drjit as dr
        import mitsuba as mi
        from sionna.rt import PathSolver, PlanarArray, Receiver, Transmitter

        self.config = config
        self.scene = scene
        self.rain_rate_mm_h = float(rain_rate_mm_h)
        array = PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization=config.polarization)
        scene.tx_array = array
        scene.rx_array = array
        for name in list(scene.transmitters):
            scene.remove(name)
        for name in list(scene.receivers):
            scene.remove(name)
        self._mi = mi
        self._dr = dr
        self.optimize_loops = bool(optimize_loops)
        scene.add(Transmitter("rsu", position=mi.Point3f(*map(float, tx_position))))
        scene.add(Receiver("ego", position=mi.Point3f(*map(float, tx_position + np.array([0.0, 0.0, -1.0])))))
        # deterministic=True: the same scene gives the same paths in every run and process.
        self.solver = PathSolver(deterministic=True)

    def solve(self, rx_position: np.ndarray) -> LinkResult:
        """Trace the paths to `rx_position [3]` in the scene's current geometry."""
        cfg = self.config
        mi = self._mi
        self.scene.receivers["ego"].position = mi.Point3f(*map(float, rx_position))
        # Loop optimisation can make Dr.Jit trace a symbolic loop twice; the shoot-and-bounce loops already run
        # without it, and the solver's other loops give the same paths without it in about 5 % less CPU time per
        # solve, whose cost is mostly tracing (docs/simulator.md, "Measured cost").
        with self._dr.scoped_set_flag(self._dr.JitFlag.OptimizeLoops, self.optimize_loops):
            paths = self.solver(
                self.scene,
                max_depth=cfg.max_depth,
                samples_per_src=cfg.samples_per_src,
                max_num_paths_per_src=10 * cfg.samples_per_src,
                los=True,
                specular_reflection=cfg.reflection,
                diffuse_reflection=False,
                refraction=cfg.refraction,
                diffraction=cfg.diffraction,
                edge_diffraction=False,
                seed=cfg.seed,
            )
        a_real, a_imag = (np.asarray(x).reshape(-1) for x in paths.a)  # [rx,1,tx,1,P] -> [P]
        valid = np.asarray(paths.valid).reshape(-1).astype(bool)  # [rx,tx,P] -> [P]
        tau = np.asarray(paths.tau).reshape(-1)
        if valid.sum() == 0:
            return LinkResult(NO_PATH_DBM, False, 0, "[]", NO_PATH_DBM)
        interactions = np.asarray(paths.interactions).reshape(cfg.max_depth if cfg.max_depth else 1, -1)
        gain = a_real**2 + a_imag**2
        length_m = tau * SPEED_OF_LIGHT
        rain_db = rain_loss_db(length_m, cfg.frequency_hz, self.rain_rate_mm_h, _rain_polarization(cfg))
        budget = cfg.tx_power_dbm + cfg.tx_gain_dbi + cfg.rx_gain_dbi
        with np.errstate(divide="ignore"):
            path_dbm = budget + 10 * np.log10(gain) - rain_db
        idx = np.flatnonzero(valid)
        types = [_path_type(interactions[:, p]) for p in idx]
        total_mw = np.sum(10 ** (path_dbm[idx] / 10))
        rx_dbm = float(10 * np.log10(total_mw)) if total_mw > 0 else NO_PATH_DBM
        los_idx = [p for p, kind in zip(idx, types, strict=True) if kind == "los"]
        los_dbm = float(path_dbm[los_idx[0]]) if los_idx else NO_PATH_DBM
        order = np.argsort(-path_dbm[idx])
        summary = [
            {
                "type": types[k],
                "power_dbm": round(float(path_dbm[idx[k]]), 2),
                "delay_ns": round(float(tau[idx[k]] * 1e9), 3),
                "length_m": round(float(length_m[idx[k]]), 2),
            }
            for k in order
        ]
        return LinkResult(max(rx_dbm, NO_PATH_DBM), bool(los_idx), len(idx), json.dumps(summary), los_dbm)


def _rain_polarization(config: RadioConfig) -> str:
    return "vertical" if config.polarization == "V" else "horizontal"


def free_space_power_dbm(config: RadioConfig, distance_m: float | np.ndarray) -> float | np.ndarray:
    """Friis: `P_tx + G_tx + G_rx - 20 log10(4 pi d f / c)` (the LoS path in empty space)."""
    fspl = 20 * np.log10(4 * np.pi * np.asarray(distance_m) * config.frequency_hz / SPEED_OF_LIGHT)
    return config.tx_power_dbm + config.tx_gain_dbi + config.rx_gain_dbi - fspl
