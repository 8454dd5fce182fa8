"""The model starts where the whip starts: observed, ideal and fitted starts against known truth."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.config import FitParams, SimulationParams
from pipeline.fit_one import fit_order
from pipeline.records import FitResult, StationTracks, default_station_s_m
from pipeline.reference import ReferenceParams, compute_reference, stations_from_nodes
from tests.numpy_prbm import NumpyPrbm

FPS = 240.0
STILL_FRAMES = 12  # 50 ms at rest before release, as the renderer films it
S_M = default_station_s_m(1.0)
# The target: a start that is not the ideal one must not move K_theta by more than 5 %.
START_BIAS = 0.05


def _with_still_frames(t_after_s: np.ndarray, after_m: np.ndarray, start_m: np.ndarray) -> tuple:
    """Frames at rest before release (the start shape), then the motion; times (T,), stations (T, S, 2)."""
    t_s = np.concatenate([np.arange(-STILL_FRAMES, 1) / FPS, t_after_s])
    return t_s, np.concatenate([np.repeat(start_m[None], STILL_FRAMES + 1, axis=0), after_m])


def _noisy(t_s, stations_m, rng, noise_m) -> StationTracks:
    return StationTracks(t_s, S_M, stations_m + rng.normal(0.0, noise_m, stations_m.shape))


def test_a_release_below_horizontal_biases_the_ideal_start_not_the_observed_one(spec, rng):
    """An independent PRBM (numpy, absolute angles) released 5 degrees below horizontal, 1 mm noise:
    the paper's ideal start misses K_theta by tens of per cent (29 % for 9R at K_theta = 0.05 with
    Eq. 12 damping), the observed and fitted starts recover it."""
    order = int(rng.choice([4, 9]))
    k_theta = 10 ** rng.uniform(-1.6, -0.5)
    truth = NumpyPrbm(order, k_theta, damping_scale=1.0)
    q0 = np.full(order + 1, math.radians(-5.0))
    t_after = np.arange(1, 241) / FPS
    after = np.array([truth.stations(x[: order + 1], S_M) for x in truth.simulate(t_after, q0)])
    tracks = _noisy(*_with_still_frames(t_after, after, truth.stations(q0, S_M)), rng, 1e-3)
    simulation = SimulationParams(damping="eq12")
    found = {
        start: fit_order(spec, order, tracks, simulation, FitParams(start=start))
        for start in ("ideal", "observed", "fitted")
    }
    assert abs(found["ideal"].k_theta / k_theta - 1) > 3 * START_BIAS  # the bias this fixes
    for start in ("observed", "fitted"):
        assert found[start].start == start and found[start].success
        # Same model as the truth, 2900 noisy stations: well inside the target.
        assert abs(found[start].k_theta / k_theta - 1) < START_BIAS / 5
        # The release angle to a few hundredths of a degree (noise of 1 mm at up to 1 m).
        assert math.degrees(found[start].release_angle_rad) == pytest.approx(-5.0, abs=0.3)


def _rod_tracks(spec, rng, noise_m: float, **start) -> StationTracks:
    motion = compute_reference(
        spec, ReferenceParams(duration_s=0.6, output_rate_hz=FPS, backend="pyelastica", **start)
    )
    stations = stations_from_nodes(motion)
    return _noisy(*_with_still_frames(motion.t_s[1:], stations[1:], stations[0]), rng, noise_m)


@pytest.mark.slow
def test_the_observed_start_does_not_bias_k_theta_on_a_cosserat_rod(spec, rng):
    """A Cosserat rod (not the PRBM) released 5 degrees below horizontal, and one released sagging on its
    tip support, each fitted from its observed start: K_theta within 5 % of the fit of the same rod
    released straight and horizontal from the ideal start. The ideal start misses it on both."""
    pytest.importorskip("elastica")
    simulation = SimulationParams(damping="off")  # the rod is undamped
    params = FitParams(window_s=0.6)
    sag_m = rng.uniform(0.01, 0.04)  # a whip resting on a support at its tip sags centimetres
    noise_m = rng.uniform(5e-4, 1.5e-3)
    flat = _rod_tracks(spec, rng, noise_m)
    starts = {"5 deg below": {"release_angle_deg": -5.0}, f"sag {sag_m * 1e3:.0f} mm": {"sag_m": sag_m}}
    for order in (4, 19):
        reference = fit_order(spec, order, flat, simulation, FitParams(window_s=0.6, start="ideal")).k_theta
        for name, start in starts.items():
            tracks = _rod_tracks(spec, rng, noise_m, **start)
            observed = fit_order(spec, order, tracks, simulation, params)
            ideal = fit_order(spec, order, tracks, simulation, FitParams(window_s=0.6, start="ideal"))
            assert observed.start == "observed"
            assert abs(observed.k_theta / reference - 1) < START_BIAS, (order, name)
            assert abs(ideal.k_theta / reference - 1) > START_BIAS, (order, name)


def test_a_release_frame_hiding_part_of_the_whip_falls_back_to_the_ideal_start_with_a_note(spec, rng):
    truth = NumpyPrbm(4, 0.05)
    t_after = np.arange(1, 121) / FPS
    after = np.array([truth.stations(x[:5], S_M) for x in truth.simulate(t_after)])
    tracks = _noisy(*_with_still_frames(t_after, after, truth.stations(np.zeros(5), S_M)), rng, 1e-3)
    valid = tracks.valid.copy()
    # Something hides the tip until after the first frame after release (4 ms: its fall there, 0.13 mm,
    # is below a tenth of the 1 mm noise, so that frame would still count as the release shape).
    valid[: STILL_FRAMES + 2, -1] = False
    hidden = StationTracks(tracks.t_s, S_M, np.where(valid[..., None], tracks.stations_m, np.nan), valid)
    result = fit_order(spec, 4, hidden, SimulationParams(damping="off"), FitParams(window_s=0.5))
    assert result.start == "ideal"
    assert len(result.notes) == 1 and "does not show the whole whip (station 10 not seen)" in result.notes[0]
    assert "ideal start" in result.notes[0]
    # The document keeps both through JSON.
    again = FitResult.from_json(json.loads(json.dumps(result.to_json())))
    assert again.notes == result.notes and again.start == "ideal"
