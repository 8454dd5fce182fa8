import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.cli import EXIT_ERROR, EXIT_OK, EXIT_USAGE, main
from pipeline.config import WhipSpec
from pipeline.prbm import build_model
from pipeline.simulate import simulate

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_simulate_writes_table_plot_and_manifest(tmp_path, capsys):
    out = tmp_path / "run" / "N4.csv"
    plot = tmp_path / "run" / "N4.png"
    code = main(
        [
            "simulate",
            "--order",
            "4",
            "--k-theta",
            "1e-4",
            "--duration",
            "1",
            "--fps",
            "50",
            "--table",
            str(out),
            "--plot",
            str(plot),
        ]
    )
    assert code == EXIT_OK
    table = pd.read_csv(out)
    assert list(table.columns) == ["t_s", "station", "s_m", "x_m", "y_m", "valid"]
    assert len(table) == 51 * 11
    # The table holds the same motion as the library call.
    expected = simulate(build_model(WhipSpec(), 4), 1e-4, np.arange(51) / 50).stations_m
    got = table[["x_m", "y_m"]].to_numpy().reshape(51, 11, 2)
    np.testing.assert_allclose(got, expected, atol=1e-8)
    assert plot.read_bytes()[:8] == PNG_MAGIC and plot.stat().st_size > 20_000
    manifest = json.loads((tmp_path / "run" / "N4.csv.manifest.json").read_text())
    assert manifest["order"] == 4 and manifest["config"]["whip"]["length_m"] == 1.0
    assert set(manifest["timings_s"]) == {"build_s", "simulate_s", "write_s"}
    assert "stations:" in capsys.readouterr().out
    assert not list((tmp_path / "run").glob("*.part"))


def test_simulate_parquet_and_config(tmp_path):
    config = tmp_path / "whip.toml"
    config.write_text('[whip]\nlength_m = 2.0\n[simulation]\ndamping = "off"\n')
    out = tmp_path / "s.parquet"
    assert (
        main(["simulate", "--order", "2", "--duration", "0.2", "--config", str(config), "--table", str(out)])
        == 0
    )
    table = pd.read_parquet(out)
    assert table["s_m"].max() == pytest.approx(2.0)


@pytest.mark.parametrize(
    ("arguments", "fragment"),
    [
        (["--order", "0"], "order"),
        (["--order", "200"], "order"),
        (["--k-theta", "-1"], "k_theta"),
        (["--duration", "0"], "--duration"),
        (["--fps", "-5"], "--fps"),
        (["--table", "table.txt"], ".csv or .parquet"),
        (["--config", "missing.toml"], "config file not found"),
    ],
)
def test_bad_simulate_arguments_give_one_line(tmp_path, capsys, arguments, fragment):
    out = tmp_path / "x.csv"
    full = ["simulate", "--duration", "0.1", "--table", str(out), *arguments]
    if "--table" in arguments:
        full = [
            "simulate",
            "--duration",
            "0.1",
            *[str(tmp_path / a) if a.endswith(".txt") else a for a in arguments],
        ]
    if "--config" in arguments:
        full = [*full[:-1], str(tmp_path / "missing.toml")]
    assert main(full) == EXIT_ERROR
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("whip: error:") and fragment in err
    assert "Traceback" not in err
    assert not out.exists()


def test_bad_config_key_is_named(tmp_path, capsys):
    config = tmp_path / "whip.toml"
    config.write_text("[whip]\nlenght_m = 2.0\n")
    assert main(["simulate", "--config", str(config), "--table", str(tmp_path / "x.csv")]) == EXIT_ERROR
    assert "whip.lenght_m: unknown key" in capsys.readouterr().err


def test_unwritable_output_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert main(["simulate", "--duration", "0.1", "--table", str(blocker / "x.csv")]) == EXIT_ERROR
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot write" in err


def test_failed_write_leaves_earlier_result_intact(tmp_path, monkeypatch):
    out = tmp_path / "x.csv"
    out.write_text("earlier result\n")

    def broken(*_args, **_kwargs):
        raise KeyboardInterrupt  # as if the user pressed Ctrl-C mid-write

    monkeypatch.setattr(pd.DataFrame, "to_csv", broken)
    assert main(["simulate", "--duration", "0.1", "--table", str(out)]) == 130
    assert out.read_text() == "earlier result\n"
    assert not list(tmp_path.glob("*.part"))


def test_debug_shows_the_traceback(tmp_path, capsys):
    assert main(["--debug", "simulate", "--order", "0", "--table", str(tmp_path / "x.csv")]) == EXIT_ERROR
    assert "Traceback" in capsys.readouterr().err


def test_usage_errors_and_help():
    with pytest.raises(SystemExit) as caught:
        main(["simulate", "--order", "four"])
    assert caught.value.code == EXIT_USAGE
    with pytest.raises(SystemExit) as caught:
        main(["simulate", "--help"])
    assert caught.value.code == 0


def test_the_installed_console_script_runs():
    """The ``whip`` executable the install put beside this interpreter (not ``python -m``)."""
    script = Path(sys.executable).parent / "whip"
    assert script.is_file(), f"{script}: the package's console script is not installed"
    completed = subprocess.run([str(script), "--version"], capture_output=True, text=True, check=False)
    assert completed.returncode == 0 and "whip-pipeline" in completed.stdout
