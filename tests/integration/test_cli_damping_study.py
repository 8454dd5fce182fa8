"""whip process --study damping on the bundled sample: the study is fitted, cached, and in the report."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.cli import main

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "videos" / "sample.mp4"
CALIBRATION = REPO / "calibration" / "sample"
# Two short orders and a short window keep the study to seconds; the laws are the default four.
FAST = "[fit]\nwindow_s = 0.5\nstudy_holdout_s = 0.15\n[execution]\nworkers = 1\n"


def test_the_damping_study_is_fitted_cached_and_reported(tmp_path, capsys):
    config = tmp_path / "whip.toml"
    config.write_text(FAST)
    out = tmp_path / "sample"
    arguments = ["process", str(SAMPLE), "--calibration", str(CALIBRATION), "--out", str(out)]
    arguments += ["--config", str(config), "--orders", "1,4", "--no-recording"]
    assert main([*arguments, "--study", "damping"]) == 0
    study = json.loads((out / "study" / "damping.json").read_text())
    laws = ["eq12", "consistent", "kelvin-voigt", "off"]
    assert study["laws"] == laws and study["orders"] == [1, 4]
    assert sorted((fit["damping"], fit["order"]) for fit in study["fits"]) == sorted(
        (law, order) for law in laws for order in (1, 4)
    )
    html = (out / "report.html").read_text()
    assert "The damping-law study" in html and "The data prefer" in html
    assert (out / "figures" / "damping_study.png").is_file()
    # Nothing changed: the study is not fitted again.
    capsys.readouterr()
    assert main([*arguments, "--study", "damping"]) == 0
    assert json.loads((out / "manifest.json").read_text())["cache_hits"]["study"] is True
    # Without --study the study is set aside, and the report no longer shows it.
    assert main(arguments) == 0
    assert not (out / "study" / "damping.json").exists()
    assert (out / "stale" / "study" / "damping.json").is_file()
    assert "The damping-law study" not in (out / "report.html").read_text()
