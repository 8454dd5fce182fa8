"""The hub's drive angle on rendered H.264 footage against the truth, per compression level.

Run from the repository root: ``python benchmarks/bench_hub.py [--clips 24] [--seed 1]``.

Renders ``--clips`` driven scenes (``whip synth``'s hub: 5 cm, its arm 1.5 cm
wide, 1280x720 at 240 fps, 2.2 mm a pixel) turning from rest as
theta(t) = A (1 - cos 2 pi f t) / 2 with A in -40..-10 deg and f in 0.5..1.5 Hz,
on a wall drawn from smooth and four photographs, 4 frames at rest then 0.3 s,
compressed at a CRF drawn from 18..28; the whip's own motion is the bundled
reference rod (the hub hides its root, so it does not touch the measure). Each
frame's arm is measured in bands of rings (:func:`pipeline.hub.band_angles_rad`)
and smoothed in time three ways: a cubic smoothing spline centred on the bands'
mean (generalised cross-validation); the bands' mean as one series through
:func:`pipeline.hub.smooth_drive`, which follows the frames that lead where the
arm turns (the baseline: as one profile over all rings was before); and each
band's series through it, the drive their mean (the method). Printed per CRF band:
the worst frame's error over the clips (the
target is the issue's half degree in every frame), the median clip's worst
frame, and the error at rest (before release: compression's own, which no fit
over time removes); the drive's standard uncertainty from the footage (the
frames' scatter about it, the bands' spread at rest and their smoothed series' disagreement,
``BaseDrive.sigma_rad``), median, the largest ratio of a clip's worst frame to it and the share of clips
whose worst frame is within two of it (the 95 % a user reads into two sigmas); and the leading fit's worst
frame when the pivot is off by 0.3 px in a random direction (a pivot found from the whip's
motion is known to about that), beside the pivot's share of the uncertainty
that ``pipeline.hub.drive_uncertainty`` reports for it; and the same with the
pivot combined with the hub's centre from its rim (``pipeline.hub.combined_anchor``), for the
pivot 0.3 px off (with the ratio of its worst frame to the whole uncertainty the drive states) and
for the exact pivot given the same uncertainty. The load average is
printed: the numbers do not depend on it, the time does.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.interpolate import make_smoothing_spline

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's pipeline, not an installed copy
REFERENCE = REPO / "tests" / "data" / "reference" / "rod_0p6s.npz"
WALLS = ("smooth", "brick", "gravel", "coffee", "grass")
BANDS = ((18, 20), (21, 24), (25, 28))
TARGET_DEG = 0.5
DURATION_S = 0.3
PIVOT_OFF_PX = 0.3


def clip(seed: int, folder: Path) -> dict:
    """One rendered, compressed and decoded clip: its drive, CRF and per-frame measure and truth."""
    from pipeline import hub
    from pipeline.camera import Anchor, pivot_pixel, pixel_size_m
    from pipeline.config import WhipSpec
    from pipeline.jobs.synth import driven_scene
    from pipeline.reference import motion_from_arrays
    from pipeline.synthetic import SceneParams, frame_times_s, render_whip_video, scene_anchor, scene_camera
    from pipeline.video import FrameReader, write_video

    rng = np.random.default_rng(seed)
    amplitude_rad, frequency_hz = math.radians(rng.uniform(-40, -10)), rng.uniform(0.5, 1.5)
    crf, wall = int(rng.integers(18, 29)), str(rng.choice(WALLS))
    scene = driven_scene(SceneParams(seed=seed, still_frames=4, exposure_s=2e-4, blur_samples=2, wall=wall))

    def drive(t_s: float) -> float:
        return amplitude_rad * 0.5 * (1 - math.cos(2 * math.pi * frequency_hz * max(t_s, 0.0)))

    with np.load(REFERENCE) as arrays:
        motion = motion_from_arrays(arrays)
    camera = scene_camera()
    anchor = scene_anchor(camera)
    path = folder / f"hub{seed}.mp4"
    frames = render_whip_video(camera, WhipSpec(), motion, scene, DURATION_S, hub_angle=drive)
    write_video(path, frames, scene.fps, crf=crf)
    t_s = frame_times_s(scene, DURATION_S)
    bands = hub.band_angles_rad(
        FrameReader(path, pixel_format="gray"),
        camera,
        anchor,
        radius_m=scene.hub_radius_m,
        arm_m=scene.hub_arm_m,
    )
    measured = hub.bands_mean_rad(bands)
    truth = np.array([drive(t) for t in t_s])
    centred = make_smoothing_spline(t_s, measured)(t_s)
    # The baseline: the bands' mean smoothed as one series (as one profile over all rings was).
    one_series = hub.smooth_drive(t_s, measured, source="bench").angle_rad
    smoothed = hub.smooth_drive(t_s, bands, source="bench")
    lead = smoothed.angle_rad
    rest = t_s < 0
    direction = rng.uniform(0, 2 * math.pi)
    off_m = PIVOT_OFF_PX * pixel_size_m(camera, pivot_pixel(camera, anchor))
    off = off_m * np.array([math.cos(direction), math.sin(direction)])
    moved = Anchor(
        anchor.pivot_board_m + off @ anchor.world_axes_board,
        anchor.world_axes_board,
        anchor.source,
        pivot_sigma_px=PIVOT_OFF_PX,
    )
    hub_size = {"radius_m": scene.hub_radius_m, "arm_m": scene.hub_arm_m}
    off_measured = hub.band_angles_rad(FrameReader(path, pixel_format="gray"), camera, moved, **hub_size)
    off_lead = hub.smooth_drive(t_s, off_measured, source="bench").angle_rad
    _, pivot_rad = hub.drive_uncertainty(0.0, camera, moved, radius_m=scene.hub_radius_m)
    # The rim's centre combined with the pivot 0.3 px off, and with the exact pivot given the same sigma
    # (a pivot from the motion that happened to be right: the combination must not spoil it much).
    combined = {}
    for name, given in (("off", moved), ("exact", replace(anchor, pivot_sigma_px=PIVOT_OFF_PX))):
        rim = hub.rim_centre(
            FrameReader(path, pixel_format="gray"), camera, given, radius_m=scene.hub_radius_m
        )
        about = hub.combined_anchor(given, rim)
        angles = hub.band_angles_rad(FrameReader(path, pixel_format="gray"), camera, about, **hub_size)
        combined_drive = hub.smooth_drive(t_s, angles, source="bench")
        worst_deg = float(np.abs(np.degrees(combined_drive.angle_rad - truth)).max())
        combined[f"combined_{name}_deg"] = worst_deg
        combined[f"combined_{name}_px"] = float(
            np.hypot(*(pivot_pixel(camera, about) - pivot_pixel(camera, anchor)))
        )
        _, share_rad = hub.drive_uncertainty(0.0, camera, about, radius_m=scene.hub_radius_m)
        combined[f"combined_{name}_sigma_deg"] = math.degrees(share_rad or math.nan)
        # The drive's whole stated uncertainty (the frames' scatter and the centre's share), as hub_drive
        # reports it, against the clip's worst frame: above about 3 the uncertainty is not honest.
        total_rad, _ = hub.drive_uncertainty(
            combined_drive.sigma_rad or 0.0, camera, about, radius_m=scene.hub_radius_m
        )
        combined[f"combined_{name}_ratio"] = worst_deg / math.degrees(total_rad)
    return {
        "seed": seed,
        "crf": crf,
        "wall": wall,
        "amplitude_deg": math.degrees(amplitude_rad),
        "frequency_hz": frequency_hz,
        "centred_deg": float(np.abs(np.degrees(centred - truth)).max()),
        "one_series_deg": float(np.abs(np.degrees(one_series - truth)).max()),
        "lead_deg": float(np.abs(np.degrees(lead - truth)).max()),
        "rest_deg": float(np.abs(np.degrees(measured[rest] - truth[rest])).max()),
        "sigma_deg": math.degrees(smoothed.sigma_rad or math.nan),
        "pivot_off_deg": float(np.abs(np.degrees(off_lead - truth)).max()),
        "pivot_sigma_deg": math.degrees(pivot_rad or math.nan),
        **combined,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=24)
    parser.add_argument("--seed", type=int, default=1, help="first clip's seed (the others follow)")
    args = parser.parse_args()
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    started = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for seed in range(args.seed, args.seed + args.clips):
            row = clip(seed, Path(folder))
            rows.append(row)
            print(
                f"seed {seed:3d}  CRF {row['crf']}  {row['wall']:<7} A {row['amplitude_deg']:6.1f} deg  "
                f"f {row['frequency_hz']:.2f} Hz  worst frame: centred {row['centred_deg']:.2f}  "
                f"one series {row['one_series_deg']:.2f}  "
                f"leading {row['lead_deg']:.2f}  at rest {row['rest_deg']:.2f}  "
                f"sigma {row['sigma_deg']:.2f}  "
                f"pivot off: {row['pivot_off_deg']:.2f} (its sigma {row['pivot_sigma_deg']:.2f}) deg  "
                f"combined with the rim: off {row['combined_off_deg']:.2f} deg "
                f"({row['combined_off_px']:.2f} px, sigma {row['combined_off_sigma_deg']:.2f}), "
                f"exact {row['combined_exact_deg']:.2f} deg ({row['combined_exact_px']:.2f} px)",
                flush=True,
            )
    wall_s = time.perf_counter() - started
    print(f"\n{len(rows)} clips in {wall_s:.0f} s; target {TARGET_DEG} deg in every frame")
    print(
        "| CRF | clips | centred fit: worst / median | one series: worst / median "
        "| leading fit per band: worst / median | at rest: worst "
        "| sigma: median, worst frame / sigma, within 2 sigma "
        f"| pivot {PIVOT_OFF_PX} px off: worst (its sigma) "
        "| + rim: worst / median (sigma), worst frame / whole sigma (within 2) "
        "| exact pivot + rim: worst / median |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for low, high in BANDS:
        band = [row for row in rows if low <= row["crf"] <= high]
        if not band:
            continue

        def stat(key: str, band: list = band) -> str:
            values = [row[key] for row in band]
            return f"{max(values):.2f} / {np.median(values):.2f}"

        sigma = np.median([row["sigma_deg"] for row in band])
        combined_sigma = np.median([row["combined_off_sigma_deg"] for row in band])
        ratio = max(row["lead_deg"] / row["sigma_deg"] for row in band)
        within = np.mean([row["lead_deg"] <= 2 * row["sigma_deg"] for row in band])
        within_combined = np.mean([row["combined_off_ratio"] <= 2 for row in band])
        print(
            f"| {low}-{high} | {len(band)} | {stat('centred_deg')} | {stat('one_series_deg')} | "
            f"{stat('lead_deg')} | "
            f"{max(row['rest_deg'] for row in band):.2f} | {sigma:.2f}, {ratio:.1f}, {within:.0%} | "
            f"{max(row['pivot_off_deg'] for row in band):.2f} ({band[0]['pivot_sigma_deg']:.2f}) | "
            f"{stat('combined_off_deg')} ({combined_sigma:.2f}), "
            f"{max(row['combined_off_ratio'] for row in band):.1f} ({within_combined:.0%} within 2) | "
            f"{stat('combined_exact_deg')} |"
        )


if __name__ == "__main__":
    main()
