"""The station-table and sweep-table codecs: round trips, minimal tables, and errors that name the column."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.records import FitResult, GridPoint, StationTracks, default_station_s_m
from pipeline.tables import (
    STATION_COLUMNS,
    SWEEP_COLUMNS,
    TableError,
    station_table,
    station_tracks,
    sweep_table,
)

LENGTH_M = 1.3


def full_tracks(rng, n_t=7, n_s=11) -> StationTracks:
    """Tracks with every optional field, some stations unseen and some seen but not valid."""
    stations_m = rng.normal(0.0, 0.5, (n_t, n_s, 2))
    stations_m[2, 7:] = np.nan
    valid = np.all(np.isfinite(stations_m), axis=2)
    valid[4] = False  # a bad-length frame: seen, kept for inspection, not valid
    return StationTracks(
        t_s=np.sort(rng.uniform(-0.1, 1.0, n_t)),
        station_s_m=default_station_s_m(LENGTH_M, n_s),
        stations_m=stations_m,
        valid=valid,
        frame=np.arange(3, 3 + n_t),
        stations_px=rng.uniform(0, 1280, (n_t, n_s, 2)),
        quality=np.array(["ok"] * 4 + ["bad_length"] + ["ok"] * (n_t - 5), dtype=object),
        length_m=rng.uniform(0.9, 1.1, n_t),
    )


def assert_same(a: StationTracks, b: StationTracks) -> None:
    np.testing.assert_array_equal(a.t_s, b.t_s)
    np.testing.assert_array_equal(a.station_s_m, b.station_s_m)
    np.testing.assert_array_equal(a.stations_m, b.stations_m)
    np.testing.assert_array_equal(a.valid, b.valid)
    for name in ("frame", "stations_px", "quality", "length_m"):
        left, right = getattr(a, name), getattr(b, name)
        assert (left is None) == (right is None), name
        if left is not None:
            np.testing.assert_array_equal(left, right)


def test_a_full_record_survives_the_table_in_any_row_order(rng):
    tracks = full_tracks(rng)
    table = station_table(tracks)
    assert list(table.columns) == [c.name for c in STATION_COLUMNS]
    shuffled = table.sample(frac=1.0, random_state=3)
    assert_same(station_tracks(shuffled, length_m=LENGTH_M), tracks)


def test_constants_go_first_and_are_ignored_on_reading(rng):
    tracks = StationTracks(np.arange(3) / 10, default_station_s_m(1.0), rng.normal(size=(3, 11, 2)))
    table = station_table(tracks, constants={"order": 9})
    assert table.columns[0] == "order" and (table.order == 9).all()
    assert_same(station_tracks(table), tracks)


def test_a_minimal_table_reads_with_the_whip_length(rng):
    n_t, n_s = 5, 11
    xy = rng.normal(size=(n_t, n_s, 2))
    table = pd.DataFrame(
        {
            "frame": np.repeat(np.arange(n_t), n_s),
            "t_s": np.repeat(np.arange(n_t) / 240.0, n_s),
            "station": np.tile(np.arange(n_s), n_t),
            "x_m": xy[..., 0].ravel(),
            "y_m": xy[..., 1].ravel(),
        }
    )
    tracks = station_tracks(table, length_m=LENGTH_M)
    np.testing.assert_allclose(tracks.station_s_m, np.linspace(0, LENGTH_M, n_s))
    assert tracks.valid.all() and tracks.quality is None and tracks.stations_px is None
    with pytest.raises(TableError, match="'s_m' is missing and the whip length is not known"):
        station_tracks(table)


def test_a_missing_row_is_an_unseen_station(rng):
    table = station_table(full_tracks(rng))
    dropped = table.drop(index=table[(table.frame == 5) & (table.station == 3)].index)
    tracks = station_tracks(dropped, length_m=LENGTH_M)
    row = list(tracks.frame).index(5)
    assert np.isnan(tracks.stations_m[row, 3]).all() and not tracks.valid[row, 3]


@pytest.mark.parametrize("column", [c.name for c in STATION_COLUMNS if c.required])
def test_a_missing_required_column_is_named(rng, column):
    table = station_table(full_tracks(rng)).drop(columns=column)
    with pytest.raises(TableError, match=f"tracks.parquet: column '{column}' is missing"):
        station_tracks(table, length_m=LENGTH_M, source="tracks.parquet")


@pytest.mark.parametrize(
    ("column", "value"),
    [
        ("valid", "yes"),
        ("station", 1.5),
        ("frame", "three"),
        ("x_m", "left"),
        ("quality", 3.0),
        ("t_s", None),
    ],
)
def test_a_malformed_column_is_named(rng, column, value):
    table = station_table(full_tracks(rng))
    table[column] = table[column].astype(object)
    table.loc[table.index[4], column] = value
    with pytest.raises(TableError, match=f"column '{column}'"):
        station_tracks(table, length_m=LENGTH_M)


def test_duplicate_rows_a_second_time_per_frame_and_another_length_are_refused(rng):
    table = station_table(full_tracks(rng))
    with pytest.raises(TableError, match="more than one row"):
        station_tracks(pd.concat([table, table.iloc[:1]]), length_m=LENGTH_M)
    skewed = table.copy()
    skewed.loc[skewed.index[1], "t_s"] += 1e-3
    with pytest.raises(TableError, match="one time per frame"):
        station_tracks(skewed, length_m=LENGTH_M)
    with pytest.raises(TableError, match=f"whip of {LENGTH_M:g} m but the config says 1 m"):
        station_tracks(table, length_m=1.0)


def test_the_sweep_table_has_its_one_layout_sorted_by_order():
    point = GridPoint(-2.0, 0.1, 0.01, 1.0, (0.0, 1.0))
    fits = [
        FitResult(order, 10.0**-order, -order, (-order - 0.1, -order + 0.1), 1e-3, 1.0, 0.0, 1e-4, 0.002,
                  0.5, 2.0, 100.0, 500, 50, "Solve_Succeeded", True, 4, 1.5, -2.0, (point,))
        for order in (9, 1, 4)
    ]  # fmt: skip
    table = sweep_table(fits)
    assert list(table.columns) == [c.name for c in SWEEP_COLUMNS]
    assert list(table.order) == [1, 4, 9]
    assert table.k_n_m_per_rad.tolist() == [1e-3] * 3 and table.rms_m.tolist() == [0.002] * 3
    assert list(sweep_table([]).columns) == [c.name for c in SWEEP_COLUMNS]


def test_the_readme_shows_both_schemas_as_the_code_has_them():
    from pathlib import Path

    from pipeline.tables import schema_markdown

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    assert schema_markdown(STATION_COLUMNS) in readme
    assert schema_markdown(SWEEP_COLUMNS) in readme
