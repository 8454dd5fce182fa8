"""The printing of outcomes: a calibration, the fits' table, the verdict, a study's table."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from pipeline.cli.common import warn


def print_calibration(outcome) -> None:
    """The calibration's numbers, its plane and its warnings, as ``whip calibrate`` shows them."""
    camera = outcome.camera
    k = camera.camera_matrix
    total = len(camera.views_used) + len(camera.views_rejected)
    print(f"views used      {len(camera.views_used)} of {total}")
    print(
        f"views rejected  {len(camera.views_rejected)}"
        + "".join(f"\n  {name}: {reason}" for name, reason in camera.views_rejected)
    )
    held = None if camera.model_selection is None else camera.model_selection.held_out_rms_px
    held_text = "" if held is None else f" (held-out {held[camera.distortion_model]:.3f} px)"
    print(f"RMS             {camera.rms_px:.3f} px{held_text}")
    sigma = None if camera.uncertainty is None else 3.0 * camera.uncertainty.sigma_matrix_px
    pm = (lambda i: "") if sigma is None else (lambda i: f" +- {sigma[i]:.2f}")
    print(
        f"fx, fy          {k[0, 0]:.2f}{pm(0)}, {k[1, 1]:.2f}{pm(1)} px"
        + ("" if sigma is None else " (3 sigma)")
    )
    print(
        f"cx, cy          {k[0, 2]:.2f}{pm(2)}, {k[1, 2]:.2f}{pm(3)} px"
        + ("" if sigma is None else " (3 sigma)")
    )
    _print_model(camera)
    _print_distortion(camera)
    _print_per_view(camera)
    if camera.plane is None:
        print("plane           none: intrinsics only (add plane.png to map pixels to the swing plane)")
    else:
        _print_plane(camera.plane)
        if outcome.pixel_size_at_pivot_m is None:
            print("pixel at pivot  unknown until tracking locates the pivot (no pivot_mm in board.toml)")
        else:
            print(f"pixel at pivot  {outcome.pixel_size_at_pivot_m * 1000:.3f} mm")
    for warning in outcome.warnings:
        warn(warning)
    print(f"camera model    {outcome.camera_path}")


def _print_model(camera) -> None:
    selection = camera.model_selection
    if selection is None:
        print(f"distortion      {camera.distortion_model}")
        return
    held = ", ".join(f"{name} {rms:.3f}" for name, rms in selection.held_out_rms_px.items())
    print(f"distortion      {selection.chosen}: {selection.reason}")
    print(f"  held-out RMS  {held} px")


def _print_distortion(camera) -> None:
    sigma = None if camera.uncertainty is None else 3.0 * camera.uncertainty.sigma_distortion
    parts = [
        f"{name} {value:.5g}" + ("" if sigma is None else f" +- {sigma[i]:.2g}")
        for i, (name, value) in enumerate(zip(camera.distortion_names, camera.distortion, strict=True))
    ]
    note = "" if sigma is None else " (3 sigma)"
    for start in range(0, len(parts), 4):
        label = "coefficients" if start == 0 else ""
        end = note if start + 4 >= len(parts) else ","
        print(f"  {label:<14}{', '.join(parts[start : start + 4])}{end}")


def _print_per_view(camera) -> None:
    errors = camera.per_view_rms_px
    if not errors:
        return
    cells = [f"{name} {errors[name]:.3f}" for name in camera.views_used]
    width = max(len(c) for c in cells) + 2
    print("per-view RMS (px)")
    for start in range(0, len(cells), 4):
        print("  " + "".join(c.ljust(width) for c in cells[start : start + 4]).rstrip())


def _print_plane(plane) -> None:
    print(f"plane           plane.png reprojects to {plane.plane_rms_px:.3f} px RMS")
    u = plane.uncertainty
    if u is None:
        return
    tip = "" if u.tip_mm != u.tip_mm else f", {u.tip_mm:.2f} mm at the tip"  # NaN: no tip path
    print(
        f"plane error     {u.median_mm:.2f} mm median, {u.max_mm:.2f} mm max over the {u.region}{tip} "
        f"(1 sigma; 3 sigma {3 * u.max_mm:.2f} mm)"
    )


def print_failed(checks: Sequence) -> None:
    for check in checks:
        print(f"whip: unreliable: {check.message}", file=sys.stderr)


def print_fits(results: Sequence) -> None:
    print("order  K_theta     95% interval (log10)   K [N m/rad]  RMS [mm]  avg err %  status")
    for r in sorted(results, key=lambda r: r.order):
        low, high = r.interval_log10
        print(
            f"{r.order:>5}  {r.k_theta:<10.4g}  [{low:+.3f}, {high:+.3f}]       {r.k_n_m_per_rad:<11.4g}  "
            f"{1000 * r.rms_m:<8.2f}  {r.mean_average_percent:<9.2f}  {r.status}"
        )


def print_not_converged(orders: Sequence[int]) -> None:
    print(
        f"whip: error: IPOPT did not converge for order(s) {', '.join(map(str, orders))}; "
        "their results are flagged (success = false), see fits/N*.json",
        file=sys.stderr,
    )


def print_verdict(verdict) -> None:
    for note in verdict.notes:
        warn(note.message)
    if verdict.reliable:
        print(f"verdict         reliable ({verdict.preferred_order}R: every gate passed)")
        return
    print("verdict         UNRELIABLE: see the report's first lines")
    print_failed(verdict.failed)


def print_study(outcome) -> None:
    print("video             status      order  K_theta     95% interval           E equiv [GPa]  avg err %")
    for result in outcome.videos.values():
        fit = result.preferred
        if fit is None:
            print(f"{result.name:<17} {result.status:<10}  -")
            continue
        low, high = result.preferred_interval
        modulus = fit.k_theta * result.youngs_modulus_pa / 1e9
        print(
            f"{result.name:<17} {result.status:<10} {fit.order:>6}  {fit.k_theta:<10.4g}  "
            f"[{low:<8.4g}, {high:<8.4g}]   {modulus:<13.4g}  {fit.mean_average_percent:.2f}"
        )
    print(f"table           {outcome.table_csv} (and {outcome.table_parquet.name})")
    print(f"report          {outcome.report_html}")
    print(f"manifest        {outcome.manifest}")
