"""Records: StationTracks validation and selection; FitResult across JSON with its type."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.records import FitResult, GridPoint, RecordError, StationTracks, default_station_s_m


def fit_result(**changes) -> FitResult:
    values = dict(
        order=4,
        k_theta=2.5e-3,
        log10_k_theta=math.log10(2.5e-3),
        interval_log10=(-2.7, -2.5),
        k_n_m_per_rad=0.14,
        damping_scale=1.0,
        release_offset_s=0.0,
        objective=1.2e-5,
        rms_m=0.0049,
        mean_average_percent=0.41,
        max_maximum_percent=1.7,
        sum_of_squares=float("nan"),
        stations_used=2640,
        frames_used=240,
        status="Solved_To_Acceptable_Level",
        success=True,
        iterations=3,
        wall_s=0.4,
        grid_best_log10=-3.0,
        grid=(
            GridPoint(-3.0, 2e-5, 0.006, 0.5, (0.0, 0.2, float("nan"))),
            GridPoint(1.0, math.inf, math.inf, math.inf, ()),
        ),
    )
    return FitResult(**{**values, **changes})


def test_a_fit_survives_json_with_its_type():
    fit = fit_result(model_stations_m=np.zeros((2, 11, 2)))
    document = json.loads(json.dumps(fit.to_json()))
    assert document["schema"] == "whip-pipeline/fit" and "model_stations_m" not in document
    back = FitResult.from_json(document)
    assert back.order == 4 and back.interval_log10 == (-2.7, -2.5) and back.success is True
    assert math.isnan(back.sum_of_squares) and back.grid[1].objective == math.inf
    assert isinstance(back.grid[0], GridPoint) and back.grid[0].station_mean_percent[:2] == (0.0, 0.2)
    assert back.model_stations_m is None


@pytest.mark.parametrize(
    ("mutate", "fragment"),
    [
        (lambda d: d.pop("rms_m"), "N4.json: missing key 'rms_m'"),
        (lambda d: d.update(version=7), "schema version 7"),
        (lambda d: d.update(schema="x"), "not a whip-pipeline fit"),
        (lambda d: d.update(order="four"), "order"),
        (lambda d: d.update(success=1), "success"),
        (lambda d: d.update(interval_log10=[1.0]), "interval_log10"),
        (lambda d: d["grid"][0].pop("objective"), r"grid\[0\]: missing key 'objective'"),
    ],
)
def test_a_damaged_fit_file_names_the_key(mutate, fragment):
    document = json.loads(json.dumps(fit_result().to_json()))
    mutate(document)
    with pytest.raises(RecordError, match=fragment):
        FitResult.from_json(document, source="N4.json")


def test_station_tracks_check_their_shapes_and_validity(rng):
    s_m = default_station_s_m(1.0)
    xy = rng.normal(size=(4, 11, 2))
    with pytest.raises(RecordError, match="stations_m: expected shape"):
        StationTracks(np.arange(4.0), s_m, xy[:, :5])
    with pytest.raises(RecordError, match="strictly increasing"):
        StationTracks(np.array([0.0, 0.1, 0.1, 0.2]), s_m, xy)
    holed = xy.copy()
    holed[1, 2] = np.nan
    with pytest.raises(RecordError, match="valid: a station marked valid has no position"):
        StationTracks(np.arange(4.0), s_m, holed, valid=np.ones((4, 11), bool))
    tracks = StationTracks(np.arange(4.0), s_m, holed)
    assert tracks.valid.sum() == 43 and not tracks.valid[1, 2]
    with pytest.raises(ValueError, match="read-only"):
        tracks.stations_m[0, 0, 0] = 1.0


def test_selection_and_observations_keep_what_goes_with_the_times(rng):
    valid = np.ones((5, 11), bool)
    valid[3, 6:] = False  # seen but not counted
    tracks = StationTracks(
        np.arange(5) / 10.0,
        default_station_s_m(1.0),
        rng.normal(size=(5, 11, 2)),
        valid=valid,
        frame=np.arange(5) + 10,
        quality=np.array(["ok"] * 5, dtype=object),
    )
    later = tracks.select(tracks.t_s > 0.15)
    assert list(later.frame) == [12, 13, 14] and later.quality is not None and len(later.quality) == 3
    observed = later.observations()
    assert np.isnan(observed.stations_m[1, 6:]).all() and np.isfinite(observed.stations_m[1, :6]).all()
    np.testing.assert_array_equal(observed.valid, later.valid)
