"""The whip's state from its stations: chain angles, the observed start, a driven base's angle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.kinematics import (
    DriveError,
    chain_stations,
    fit_chain_angles,
    observed_start,
    release_frames,
)
from pipeline.records import StationTracks, default_station_s_m

S_M = default_station_s_m(1.0)
FPS = 240.0
# Noiseless stations of a chain they determine: only the bend penalty (1 mm per radian of bend change,
# against bend changes of a few hundredths of a radian) pulls the fit, by microradians and micrometres.
EXACT_RAD = 2e-5
EXACT_M = 2e-6


def _smooth_angles(rng: np.random.Generator, n_links: int) -> np.ndarray:
    """A whip-like bend: a random angle at the pivot and a random low-order curvature along it."""
    u = (np.arange(n_links) + 0.5) / n_links
    base, bend, wave = rng.uniform(-0.5, 0.5), rng.uniform(-0.8, 0.8), rng.uniform(-0.3, 0.3)
    return base + bend * u + wave * np.sin(math.pi * u)


@pytest.mark.parametrize("n_links", [2, 5, 10])
def test_chain_angles_of_a_determined_chain_are_recovered(rng, n_links):
    """Up to 10 links, 11 stations fix every link: the fit returns the chain's own angles."""
    for _ in range(5):
        angles = _smooth_angles(rng, n_links)
        fitted, rms_m = fit_chain_angles(chain_stations(angles, S_M, 1.0), S_M, n_links, 1.0)
        np.testing.assert_allclose(fitted, angles, atol=EXACT_RAD)
        assert rms_m < EXACT_M


def test_a_longer_chain_still_passes_through_the_stations(rng):
    """20 or 50 links are not fixed by 11 stations; the bend penalty picks a smooth chain through them."""
    for n_links in (20, 50):
        truth = _smooth_angles(rng, 400)
        stations = chain_stations(truth, S_M, 1.0)
        fitted, rms_m = fit_chain_angles(stations, S_M, n_links, 1.0)
        # A chain of straight links cannot follow a curve exactly between stations: within 0.1 mm.
        assert rms_m < 1e-4
        # and it is smooth: no zigzag between neighbouring links beyond the curve's own bend.
        assert np.abs(np.diff(fitted, 2)).max() < 10 * np.abs(np.diff(truth, 2)).max() * (400 / n_links) ** 2


def _still_then_release(
    angles: np.ndarray, rng: np.random.Generator, *, noise_m: float, frames: int = 12, rates=None
) -> StationTracks:
    """Frames before release of a chain (moving at ``rates`` rad/s if given) plus the release frame at
    +0.25 ms, with Gaussian noise; rows are t_s = (-frames .. 0) / FPS + 0.25 ms."""
    t_s = (np.arange(-frames, 1)) / FPS + 2.5e-4
    rates = np.zeros_like(angles) if rates is None else rates
    stations = np.array([chain_stations(angles + rates * t, S_M, 1.0) for t in t_s])
    return StationTracks(t_s, S_M, stations + rng.normal(0.0, noise_m, stations.shape))


def test_observed_start_of_a_whip_at_rest(rng):
    """The chain fitted to the mean of the frames before release, rates zero, with the tip hidden
    before release (a tip support) but seen in the release frame."""
    for _ in range(3):
        n_links = int(rng.integers(5, 21))
        angles = _smooth_angles(rng, n_links) * 0.2
        noise_m = rng.uniform(2e-4, 1e-3)
        tracks = _still_then_release(angles, rng, noise_m=noise_m)
        valid = tracks.valid.copy()
        valid[:-1, -1] = False
        hidden = StationTracks(tracks.t_s, S_M, np.where(valid[..., None], tracks.stations_m, np.nan), valid)
        found = observed_start(hidden, n_links, 1.0, window_s=0.05)
        assert found.at_rest and np.all(found.state.rates_rad_s == 0)
        error = np.linalg.norm(
            chain_stations(found.state.angles_rad, S_M, 1.0) - chain_stations(angles, S_M, 1.0), axis=1
        )
        # The mean of 13 frames: noise / sqrt(13) per coordinate; 4 sigma of the 2-D distance.
        assert error.max() < 4 * noise_m * math.sqrt(2 / 13)


def test_observed_start_of_a_moving_whip_gives_its_rates(rng):
    n_links = 10
    angles = _smooth_angles(rng, n_links) * 0.2
    rates = rng.uniform(-2.0, 2.0) + rng.uniform(-0.5, 0.5, n_links)  # rad/s: clearly moving
    tracks = _still_then_release(angles, rng, noise_m=2e-4, rates=rates)
    found = observed_start(tracks, n_links, 1.0, window_s=0.05)
    assert not found.at_rest
    # Angles at t = 0 (the line's value there) and rates, from 13 frames over 50 ms with 0.2 mm noise
    # on links of 0.1 m: about 2 mrad per frame and link, 2 mrad / sqrt(13) at t = 0 and
    # 2 mrad / (50 ms sqrt(13/12)) ~ 0.04 rad/s for the rate, four sigma of each (the quadratic
    # fit costs a factor of about two).
    np.testing.assert_allclose(found.state.angles_rad, angles, atol=0.01)
    np.testing.assert_allclose(found.state.rates_rad_s, rates, atol=0.4)


def test_a_release_frame_that_does_not_show_the_whole_whip_is_said(rng):
    tracks = _still_then_release(np.zeros(5), rng, noise_m=5e-4)
    valid = tracks.valid.copy()
    valid[-1, [3, 7]] = False
    hidden = StationTracks(tracks.t_s, S_M, np.where(valid[..., None], tracks.stations_m, np.nan), valid)
    frames, reason = release_frames(hidden, 0.05)
    assert frames.size == 0 and "stations 3, 7 not seen" in reason
    with pytest.raises(DriveError, match="does not show the whole whip"):
        observed_start(hidden, 5, 1.0, window_s=0.05)


def test_frames_long_after_release_are_not_taken_for_the_start(rng):
    """Only frames in which the whip cannot yet have moved by a tenth of its noise count as the release
    shape: with 1 mm of noise that is ~2.6 ms after release; a frame at 5 ms is left out."""
    tracks = _still_then_release(np.zeros(5), rng, noise_m=1e-3)
    later = StationTracks(
        np.append(tracks.t_s, 5e-3), S_M, np.concatenate([tracks.stations_m, tracks.stations_m[-1:]])
    )
    frames, _ = release_frames(later, 0.05)
    assert frames[-1] == tracks.t_s.size - 1
    without_before = StationTracks(tracks.t_s[-1:] + 5e-3, S_M, tracks.stations_m[-1:])
    assert release_frames(without_before, 0.05)[0].size == 0
