"""camera.json and anchor.json: the camera model and the whip's anchor on disk, versioned and checked."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pipeline.boards import BoardError, BoardSpec
from pipeline.camera import (
    Anchor,
    CameraError,
    CameraModel,
    Coverage,
    IntrinsicsUncertainty,
    ModelSelection,
    PlanePose,
    PlaneUncertainty,
    pivot_pixel,
    pixel_size_m,
)
from pipeline.config import DISTORTION_MODELS
from pipeline.records import RecordError

SCHEMA = "whip-pipeline/camera"
READABLE_VERSIONS = (2, 3)  # 2: five coefficients, no uncertainties (read as k1k2p1p2k3)
SCHEMA_VERSION = 3  # 3: distortion of any OpenCV length with its model, uncertainties, coverage
ANCHOR_SCHEMA = "whip-pipeline/anchor"
ANCHOR_SCHEMA_VERSION = 1


# ---------------------------------------------------------------- camera.json


def _board_to_json(board: BoardSpec) -> dict[str, Any]:
    document: dict[str, Any] = {
        "pattern": board.pattern,
        "columns": board.columns,
        "rows": board.rows,
        "square_m": board.square_m,
        "pivot_board_m": None if board.pivot_board_m is None else list(board.pivot_board_m),
    }
    if board.dictionary is not None:
        document |= {"dictionary": board.dictionary, "marker_m": board.marker_m}
    return document


def _nan_to_none(array: np.ndarray) -> Any:
    """A nested list with NaN written as null (JSON has no NaN)."""
    values = np.asarray(array, dtype=object)
    values[np.isnan(np.asarray(array, float))] = None
    return values.tolist()


def _none_to_nan(value: Any) -> np.ndarray:
    return np.array(value, dtype=object).astype(float)  # None -> nan


def _uncertainty_to_json(camera: CameraModel) -> dict[str, Any] | None:
    u = camera.uncertainty
    if u is None:
        return None
    return {
        "sigma_px": dict(zip(("fx", "fy", "cx", "cy"), u.sigma_matrix_px.tolist(), strict=True)),
        "sigma_distortion": dict(zip(camera.distortion_names, u.sigma_distortion.tolist(), strict=True)),
        "noise_px": u.noise_px,
        "correlation": u.correlation.tolist(),
        "note": "standard deviations (1 sigma); the toolbox and whip calibrate print 3 sigma",
    }


def _selection_to_json(selection: ModelSelection | None) -> dict[str, Any] | None:
    if selection is None:
        return None
    return {
        "chosen": selection.chosen,
        "held_out_rms_px": dict(selection.held_out_rms_px),
        "training_rms_px": dict(selection.training_rms_px),
        "standard_error_px2": dict(selection.standard_error_px2),
        "folds": selection.folds,
        "reason": selection.reason,
    }


def _coverage_to_json(coverage: Coverage | None) -> dict[str, Any] | None:
    if coverage is None:
        return None
    return {
        "cell_px": coverage.cell_px,
        "counts": coverage.counts.tolist(),
        "views": coverage.views.tolist(),
        "mean_residual_px": _nan_to_none(np.round(coverage.mean_residual_px, 5)),
        "rms_residual_px": _nan_to_none(np.round(coverage.rms_residual_px, 5)),
    }


def _plane_to_json(plane: PlanePose) -> dict[str, Any]:
    document: dict[str, Any] = {
        "rotation": plane.rotation.tolist(),
        "translation_m": plane.translation_m.tolist(),
        "plane_rms_px": plane.plane_rms_px,
    }
    u = plane.uncertainty
    if u is not None:
        document["uncertainty"] = {
            "region": u.region,
            "radius_m": u.radius_m,
            "max_mm": u.max_mm,
            "median_mm": u.median_mm,
            "tip_mm": None if not math.isfinite(u.tip_mm) else u.tip_mm,
            "region_px": np.round(u.region_px, 2).tolist(),
            "note": "standard uncertainty (1 sigma) of a pixel mapped to the plane, millimetres",
        }
    return document


def camera_to_json(camera: CameraModel) -> dict[str, Any]:
    """The versioned ``camera.json`` document of a camera model."""
    document: dict[str, Any] = {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "image_size": list(camera.image_size),
        "camera_matrix": camera.camera_matrix.tolist(),
        "distortion_model": camera.distortion_model,
        "distortion": dict(zip(camera.distortion_names, camera.distortion.tolist(), strict=True)),
        "rms_px": camera.rms_px,
        "per_view_rms_px": dict(camera.per_view_rms_px),
        "views_used": list(camera.views_used),
        "views_rejected": [{"name": name, "reason": reason} for name, reason in camera.views_rejected],
        "uncertainty": _uncertainty_to_json(camera),
        "model_selection": _selection_to_json(camera.model_selection),
        "coverage": _coverage_to_json(camera.coverage),
        "board": _board_to_json(camera.board),
        "plane": None,
        "plane_note": "no plane view: intrinsics only; add plane.png to map pixels to the swing plane",
    }
    if camera.plane is not None:
        document.pop("plane_note")
        document["plane"] = _plane_to_json(camera.plane)
    return document


def _get(
    document: dict, key: str, kind: type | tuple[type, ...], where: str = "", what: str = "camera.json"
) -> Any:
    if not isinstance(document, dict) or key not in document:
        raise CameraError(f"{what}: missing key {where}{key}")
    value = document[key]
    if not isinstance(value, kind) or isinstance(value, bool):
        raise CameraError(f"{what}: {where}{key} has the wrong type ({type(value).__name__})")
    return value


def _check_schema(document: Any, schema: str, versions: tuple[int, ...], what: str, fix: str) -> None:
    if not isinstance(document, dict) or document.get("schema") != schema:
        raise CameraError(f"{what}: not a whip-pipeline document of this kind (expected schema {schema!r})")
    if document.get("version") not in versions:
        expected = " or ".join(str(v) for v in versions)
        raise CameraError(
            f"{what}: schema version {document.get('version')!r} is not supported "
            f"(expected {expected}); {fix}"
        )


def _board_from_json(board_doc: dict) -> BoardSpec:
    pivot = board_doc.get("pivot_board_m")
    marker = board_doc.get("marker_m")
    return BoardSpec(
        pattern=_get(board_doc, "pattern", str, "board."),
        columns=_get(board_doc, "columns", int, "board."),
        rows=_get(board_doc, "rows", int, "board."),
        square_m=float(_get(board_doc, "square_m", (int, float), "board.")),
        pivot_board_m=None if pivot is None else tuple(pivot),
        dictionary=board_doc.get("dictionary"),
        marker_m=None if marker is None else float(marker),
    )


def _distortion_from_json(document: dict) -> tuple[str, list[float]]:
    distortion_doc = _get(document, "distortion", dict)
    if document.get("version") == 2:
        model = DISTORTION_MODELS["k1k2p1p2k3"]
    else:
        name = _get(document, "distortion_model", str)
        if name not in DISTORTION_MODELS:
            raise CameraError(
                f"camera.json: distortion_model: expected one of {', '.join(DISTORTION_MODELS)}, got {name!r}"
            )
        model = DISTORTION_MODELS[name]
    values = [float(_get(distortion_doc, k, (int, float), "distortion.")) for k in model.coefficients]
    return model.name, values


def _uncertainty_from_json(doc: dict | None, names: tuple[str, ...]) -> IntrinsicsUncertainty | None:
    if doc is None:
        return None
    sigma = _get(doc, "sigma_px", dict, "uncertainty.")
    sigma_distortion = _get(doc, "sigma_distortion", dict, "uncertainty.")
    return IntrinsicsUncertainty(
        sigma_matrix_px=np.array([float(sigma[k]) for k in ("fx", "fy", "cx", "cy")]),
        sigma_distortion=np.array([float(sigma_distortion[k]) for k in names]),
        noise_px=float(_get(doc, "noise_px", (int, float), "uncertainty.")),
        correlation=np.array(_get(doc, "correlation", list, "uncertainty."), float),
    )


def _selection_from_json(doc: dict | None) -> ModelSelection | None:
    if doc is None:
        return None
    return ModelSelection(
        chosen=_get(doc, "chosen", str, "model_selection."),
        held_out_rms_px={str(k): float(v) for k, v in _get(doc, "held_out_rms_px", dict).items()},
        training_rms_px={str(k): float(v) for k, v in _get(doc, "training_rms_px", dict).items()},
        standard_error_px2={str(k): float(v) for k, v in _get(doc, "standard_error_px2", dict).items()},
        folds=int(_get(doc, "folds", int, "model_selection.")),
        reason=str(doc.get("reason", "")),
    )


def _coverage_from_json(doc: dict | None) -> Coverage | None:
    if doc is None:
        return None
    return Coverage(
        cell_px=float(_get(doc, "cell_px", (int, float), "coverage.")),
        counts=np.array(_get(doc, "counts", list, "coverage."), np.int64),
        mean_residual_px=_none_to_nan(_get(doc, "mean_residual_px", list, "coverage.")),
        rms_residual_px=_none_to_nan(_get(doc, "rms_residual_px", list, "coverage.")),
        views=np.array(_get(doc, "views", list, "coverage."), np.int64),
    )


def _plane_from_json(plane_doc: dict | None) -> PlanePose | None:
    if plane_doc is None:
        return None
    u = plane_doc.get("uncertainty")
    uncertainty = None
    if u is not None:
        tip = u.get("tip_mm")
        uncertainty = PlaneUncertainty(
            region=str(_get(u, "region", str, "plane.uncertainty.")),
            radius_m=float(_get(u, "radius_m", (int, float), "plane.uncertainty.")),
            max_mm=float(_get(u, "max_mm", (int, float), "plane.uncertainty.")),
            median_mm=float(_get(u, "median_mm", (int, float), "plane.uncertainty.")),
            tip_mm=math.nan if tip is None else float(tip),
            region_px=np.array(_get(u, "region_px", list, "plane.uncertainty."), float).reshape(-1, 2),
        )
    return PlanePose(
        rotation=np.array(_get(plane_doc, "rotation", list, "plane."), float),
        translation_m=np.array(_get(plane_doc, "translation_m", list, "plane."), float),
        plane_rms_px=float(_get(plane_doc, "plane_rms_px", (int, float), "plane.")),
        uncertainty=uncertainty,
    )


def camera_from_json(document: Any) -> CameraModel:
    """Rebuild a camera model from ``camera.json`` (schema version 3, or 2), checking the schema.

    Raises
    ------
    CameraError
        Naming the first key that is missing or malformed.
    """
    _check_schema(document, SCHEMA, READABLE_VERSIONS, "camera.json", "recalibrate with this version of whip")
    try:
        board = _board_from_json(_get(document, "board", dict))
        model, distortion = _distortion_from_json(document)
        names = DISTORTION_MODELS[model].coefficients
        return CameraModel(
            image_size=tuple(_get(document, "image_size", list)),
            camera_matrix=np.array(_get(document, "camera_matrix", list), float),
            distortion=np.array(distortion),
            rms_px=float(_get(document, "rms_px", (int, float))),
            board=board,
            per_view_rms_px={str(k): float(v) for k, v in _get(document, "per_view_rms_px", dict).items()},
            views_used=tuple(_get(document, "views_used", list)),
            views_rejected=tuple((r["name"], r["reason"]) for r in _get(document, "views_rejected", list)),
            plane=_plane_from_json(document.get("plane")),
            distortion_model=model,
            uncertainty=_uncertainty_from_json(document.get("uncertainty"), names),
            model_selection=_selection_from_json(document.get("model_selection")),
            coverage=_coverage_from_json(document.get("coverage")),
        )
    except (ValueError, TypeError, KeyError, BoardError, RecordError) as error:
        raise CameraError(f"camera.json: malformed value ({error})") from error


# ---------------------------------------------------------------- anchor.json


def anchor_to_json(anchor: Anchor, camera: CameraModel) -> dict[str, Any]:
    """The versioned ``anchor.json`` document, with the pivot's pixel and the pixel size there."""
    pivot_px = pivot_pixel(camera, anchor)
    sigma_px = anchor.pivot_sigma_px
    pixel_m = pixel_size_m(camera, pivot_px)
    return {
        "schema": ANCHOR_SCHEMA,
        "version": ANCHOR_SCHEMA_VERSION,
        "pivot_board_m": anchor.pivot_board_m.tolist(),
        "world_x_in_board": anchor.world_axes_board[0].tolist(),
        "world_y_in_board": anchor.world_axes_board[1].tolist(),
        "source": anchor.source,
        "pivot_px": pivot_px.tolist(),
        "pivot_sigma_px": sigma_px,
        "pivot_sigma_mm": None if sigma_px is None else 1000.0 * sigma_px * pixel_m,
        "pixel_size_at_pivot_m": pixel_m,
    }


def anchor_from_json(document: Any) -> Anchor:
    """Rebuild an anchor from ``anchor.json``.

    Raises
    ------
    CameraError
        Naming the first key that is missing or malformed.
    """
    what = "anchor.json"
    _check_schema(document, ANCHOR_SCHEMA, (ANCHOR_SCHEMA_VERSION,), what, "re-run whip track")
    sigma = document.get("pivot_sigma_px")
    try:
        return Anchor(
            pivot_board_m=np.array(_get(document, "pivot_board_m", list, what=what), float),
            world_axes_board=np.array(
                [
                    _get(document, "world_x_in_board", list, what=what),
                    _get(document, "world_y_in_board", list, what=what),
                ],
                float,
            ),
            source=_get(document, "source", str, what=what),
            pivot_sigma_px=None if sigma is None else float(sigma),
        )
    except (ValueError, TypeError) as error:
        raise CameraError(f"{what}: malformed value ({error})") from error
