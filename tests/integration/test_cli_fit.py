"""whip fit through the CLI on a results folder with simulated tracks."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from pipeline import storage
from pipeline.cli import main
from pipeline.fit import SUCCESS_STATUSES
from pipeline.prbm import build_model
from pipeline.records import default_station_s_m
from pipeline.simulate import simulate

K_TRUE = 0.05


@pytest.fixture
def results_dir(tmp_path, spec):
    """Tracks of a 4R motion (K_theta = 0.05) at 100 fps, from 5 frames before release."""
    t_s = (np.arange(-5, 61)) / 100.0
    after = simulate(build_model(spec, 4), K_TRUE, t_s[t_s > 0]).stations_m
    stations = np.concatenate(
        [np.repeat(after[:1] * 0 + np.c_[default_station_s_m(1.0), np.zeros(11)], 6, 0), after]
    )
    n_t, n_s = stations.shape[:2]
    table = pd.DataFrame(
        {
            "frame": np.repeat(np.arange(n_t), n_s),
            "t_s": np.repeat(t_s, n_s),
            "station": np.tile(np.arange(n_s), n_t),
            "s_m": np.tile(default_station_s_m(1.0), n_t),
            "x_px": np.nan,
            "y_px": np.nan,
            "x_m": stations[..., 0].ravel(),
            "y_m": stations[..., 1].ravel(),
            "valid": True,
            "quality": "ok",
            "length_m": 1.0,
        }
    )
    storage.write_table(tmp_path / "tracks.parquet", table)
    return tmp_path


def test_fit_writes_each_order_and_the_sweep(results_dir, capsys):
    assert main(["fit", str(results_dir), "--orders", "1,4"]) == 0
    out = capsys.readouterr().out
    assert any(status in out for status in SUCCESS_STATUSES)
    fit4 = json.loads((results_dir / "fits" / "N4.json").read_text())
    assert fit4["k_theta"] == pytest.approx(K_TRUE, rel=1e-3)
    assert fit4["success"] and len(fit4["grid"]) == 9
    sweep = pd.read_csv(results_dir / "sweep.csv")
    assert list(sweep.order) == [1, 4]
    assert {"k_theta", "sum_of_squares", "average_error_percent", "maximum_error_percent"} <= set(
        sweep.columns
    )
    model = pd.read_parquet(results_dir / "fits" / "N4.model.parquet")
    assert model.t_s.min() > 0 and model.t_s.max() == pytest.approx(0.6)


def test_missing_tracks_is_one_clear_line(tmp_path, capsys):
    assert main(["fit", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "tracks.parquet" in err and "whip track" in err


@pytest.mark.parametrize("orders", ["0", "4,x", "200"])
def test_bad_orders_are_usage_errors(results_dir, orders, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", str(results_dir), "--orders", orders])
    assert exit_info.value.code == 2
    assert "orders" in capsys.readouterr().err


def test_solver_failure_is_flagged_and_exits_non_zero(results_dir, tmp_path, capsys):
    config = tmp_path / "whip.toml"
    config.write_text("[fit]\nmax_iter = 1\n")
    assert main(["fit", str(results_dir), "--orders", "4", "--config", str(config)]) == 1
    assert "did not converge" in capsys.readouterr().err
    assert json.loads((results_dir / "fits" / "N4.json").read_text())["success"] is False


@pytest.mark.parametrize("column", ["t_s", "station", "x_m", "y_m"])
def test_a_tracks_table_without_a_required_column_is_one_line_naming_it(results_dir, column, capsys):
    path = results_dir / "tracks.parquet"
    storage.write_table(path, pd.read_parquet(path).drop(columns=column))
    assert main(["fit", str(results_dir), "--orders", "4"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("whip: error:") and f"column '{column}' is missing" in err
    assert not (results_dir / "fits").exists()


def test_a_minimal_tracks_table_fits(results_dir, capsys):
    """frame, t_s, station, x_m, y_m are enough: arc lengths from L, every finite station valid."""
    path = results_dir / "tracks.parquet"
    storage.write_table(path, pd.read_parquet(path)[["frame", "t_s", "station", "x_m", "y_m"]])
    assert main(["fit", str(results_dir), "--orders", "4"]) == 0
    fit4 = json.loads((results_dir / "fits" / "N4.json").read_text())
    assert fit4["k_theta"] == pytest.approx(K_TRUE, rel=1e-3) and fit4["success"]


def test_repeated_orders_are_fitted_once(results_dir, capsys):
    assert main(["fit", str(results_dir), "--orders", "4,1,4"]) == 0
    assert list(pd.read_csv(results_dir / "sweep.csv").order) == [1, 4]
    assert json.loads((results_dir / "fits" / "index.json").read_text())["orders"] == [4, 1]
