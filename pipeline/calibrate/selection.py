"""Which views and which distortion model: outlier views dropped against the median view, and the model
chosen by held-out reprojection error (the simplest within one standard error of the best).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from pipeline.boards import BoardSpec, Detection
from pipeline.calibrate.fitting import CalibrationError, _fit, _per_view_rms, _solve_pose
from pipeline.camera import (
    ModelSelection,
)
from pipeline.config import DISTORTION_MODELS, CalibrationParams, DistortionModel

OUTLIER_MODEL = "k1k2p1p2k3"  # OpenCV's default model judges the views before a model is chosen


def _drop_outlier_views(
    board: BoardSpec,
    detections: dict[str, Detection],
    image_size: tuple[int, int],
    params: CalibrationParams,
) -> tuple[dict[str, Detection], list[tuple[str, str]]]:
    """Drop, one at a time, views whose RMS is far above the median of the others."""
    kept = dict(detections)
    dropped: list[tuple[str, str]] = []
    model = DISTORTION_MODELS[OUTLIER_MODEL]
    while len(kept) > 3:
        names = list(kept)
        rms = _per_view_rms(
            board, [kept[n] for n in names], _fit(board, list(kept.values()), image_size, model)
        )
        worst = int(np.argmax(rms))
        others = float(np.median(np.delete(rms, worst)))
        if rms[worst] <= params.outlier_factor * others:
            break
        dropped.append(
            (
                names[worst],
                f"reprojection error {rms[worst]:.2f} px, {rms[worst] / others:.1f}x the median view's "
                f"({others:.2f} px): blurred, misdetected or a moved board",
            )
        )
        del kept[names[worst]]
    return kept, dropped


def _folds(count: int, folds: int) -> list[np.ndarray]:
    folds = min(folds, count)
    return [np.arange(start, count, folds) for start in range(folds)]


def _held_out_square_errors(
    board: BoardSpec,
    detections: Sequence[Detection],
    image_size: tuple[int, int],
    model: DistortionModel,
    folds: list[np.ndarray],
) -> np.ndarray:
    """(V,) mean square residual of each view with the intrinsics fitted without its fold, px^2."""
    errors = np.zeros(len(detections))
    for held in folds:
        training = [d for i, d in enumerate(detections) if i not in set(held.tolist())]
        fit = _fit(board, training, image_size, model)
        for index in held:
            _, _, residual = _solve_pose(board, detections[index], fit.camera_matrix, fit.distortion)
            errors[index] = float(np.mean(np.sum(residual**2, axis=1)))
    return errors


def select_model(
    board: BoardSpec,
    detections: Sequence[Detection],
    image_size: tuple[int, int],
    params: CalibrationParams,
) -> ModelSelection:
    """Choose the distortion model by held-out reprojection error (see the module's docstring)."""
    folds = _folds(len(detections), params.holdout_folds)
    weights = np.array([len(d.ids) for d in detections], float)
    held: dict[str, np.ndarray] = {}
    training: dict[str, float] = {}
    failed: list[str] = []
    for name in params.distortion_models:
        model = DISTORTION_MODELS[name]
        try:
            held[name] = _held_out_square_errors(board, detections, image_size, model, folds)
            training[name] = _fit(board, detections, image_size, model).rms_px
        except CalibrationError:
            failed.append(name)  # a model too rich for these views: it cannot be chosen
            held.pop(name, None)
    if not held:
        raise CalibrationError(
            f"no distortion model ({', '.join(params.distortion_models)}) could be fitted to "
            f"{len(detections)} views; add views of the board in varied, tilted poses"
        )
    means = {name: float(np.mean(errors)) for name, errors in held.items()}
    best = min(means, key=means.__getitem__)
    standard_error = {}
    for name, errors in held.items():
        difference = errors - held[best]
        standard_error[name] = (
            float(np.std(difference, ddof=1) / math.sqrt(len(difference))) if len(difference) > 1 else 0.0
        )
    chosen = next(name for name in held if means[name] - means[best] <= standard_error[name])
    held_rms = {name: math.sqrt(float(np.sum(e * weights) / np.sum(weights))) for name, e in held.items()}
    folds_text = "leave-one-view-out" if len(folds) == len(detections) else f"{len(folds)}-fold over views"
    if chosen == best:
        reason = f"lowest held-out error ({folds_text}) of {', '.join(held)}"
    else:
        reason = (
            f"within one standard error of {best}'s held-out error ({folds_text}) with fewer coefficients"
        )
    if failed:
        reason += f"; {', '.join(failed)} could not be fitted"
    return ModelSelection(
        chosen=chosen,
        held_out_rms_px=held_rms,
        training_rms_px=training,
        standard_error_px2=standard_error,
        folds=len(folds),
        reason=reason,
    )
