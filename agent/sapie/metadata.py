"""Reading, writing and checking the SAPIE-CBF metadata JSON (no torch: used at run time).

The document is written by models.export.build_metadata; see there for its fields.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

METADATA_FORMAT = "swarm-sapie-cbf"
METADATA_VERSION = 2  # 2: the run-time graph (``runtime``) next to the reference model
INPUT_NAMES = ("state", "nb_state", "nb_vel", "nb_mask", "ob_pos", "ob_vel", "ob_mask")
OUTPUT_NAMES = ("h", "grad_state", "hdot_others")  # the reference export
RUNTIME_OUTPUT_NAMES = ("h",)  # the run-time graph

# Controller fields the model was trained for that must match at run time (the label
# geometry; cbf_neighbour_either compares as 0/1). Tolerance in their units (m).
MUST_MATCH = ("sensing_radius_m", "safety_distance_m", "obstacle_clearance_m", "cbf_margin_m",
              "neighbour_margin_m", "obstacle_margin_m", "cbf_neighbour_either")
MATCH_TOL = 1e-9


class ModelMetadataError(ValueError):
    """The model file or its metadata is missing, corrupt, or does not fit the config."""


SHIPPED_MODEL_PATH = Path(__file__).resolve().parent / "trained" / "sapie_cbf.onnx"


def model_path(config: Any) -> Path:
    """The ``.onnx`` a ControllerConfig names (``sapie_model``; empty: the shipped model)."""
    return Path(config.sapie_model).expanduser() if config.sapie_model else SHIPPED_MODEL_PATH


def file_sha256(path: Path) -> str | None:
    """The file's sha256 (hex), None if it cannot be read."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def describe_model(config: Any) -> str:
    """``PATH (sha256 0123456789ab)`` of the model a ControllerConfig names, for logs."""
    path = model_path(config)
    digest = file_sha256(path)
    return f"{path} (sha256 {digest[:12] if digest else 'unreadable'})"


def metadata_path(model_path: Path) -> Path:
    """``sapie_cbf.onnx`` -> ``sapie_cbf.json`` (same folder)."""
    return Path(model_path).with_suffix(".json")


def write_metadata(path: Path, meta: dict[str, Any]) -> None:
    Path(path).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")


def read_metadata(path: Path) -> dict[str, Any]:
    """Load and validate the document's format; raises ModelMetadataError."""
    path = Path(path)
    if not path.is_file():
        raise ModelMetadataError(
            f"SAPIE-CBF metadata {path} not found; run `swarm train` to produce the model "
            "and its metadata")
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelMetadataError(f"SAPIE-CBF metadata {path} is not valid JSON: {exc}") from exc
    if meta.get("format") != METADATA_FORMAT:
        raise ModelMetadataError(f"{path} is not a SAPIE-CBF metadata file")
    if meta.get("format_version") != METADATA_VERSION:
        raise ModelMetadataError(
            f"{path} has metadata format {meta.get('format_version')}, this code reads "
            f"{METADATA_VERSION}; retrain with `swarm train`")
    names = [i.get("name") for i in meta.get("inputs", [])]
    if tuple(names) != INPUT_NAMES:
        raise ModelMetadataError(f"{path}: inputs {names} != expected {list(INPUT_NAMES)}")
    for key in ("features", "safety", "model_sha256", "runtime"):
        if key not in meta:
            raise ModelMetadataError(f"{path}: missing {key!r}")
    runtime = meta["runtime"]
    if not isinstance(runtime, dict) or not {"file", "sha256"} <= set(runtime):
        raise ModelMetadataError(f"{path}: 'runtime' needs 'file' and 'sha256'")
    if not isinstance(runtime["file"], str) or Path(runtime["file"]).name != runtime["file"]:
        raise ModelMetadataError(
            f"{path}: runtime file {runtime['file']!r} must be a file name in the model's folder")
    return meta


def runtime_path(model_path: Path, meta: dict[str, Any]) -> Path:
    """The run-time graph of ``model_path`` (same folder, named in the metadata)."""
    return Path(model_path).parent / meta["runtime"]["file"]


def check_model_file(model_path: Path, meta: dict[str, Any], sha256: str | None = None) -> None:
    """The ONNX file exists and is the one the metadata describes (sha256; default the
    reference model's)."""
    model_path = Path(model_path)
    if not model_path.is_file():
        raise ModelMetadataError(
            f"SAPIE-CBF model {model_path} not found; run `swarm train` to produce it")
    digest = file_sha256(model_path)
    want = sha256 or meta["model_sha256"]
    if digest != want:
        raise ModelMetadataError(
            f"{model_path} does not match its metadata (sha256 {digest[:12]} vs "
            f"{want[:12]}); the files are from different training runs")


def check_config(meta: dict[str, Any], config: Any) -> list[str]:
    """Raise if the label geometry differs from ``config`` (a ControllerConfig); return
    warnings for softer differences (alpha, input limits) that only shift performance."""
    safety = meta["safety"]
    bad = [
        f"{k}: model {safety.get(k)} vs config {getattr(config, k)}"
        for k in MUST_MATCH
        if k not in safety or abs(float(safety[k]) - float(getattr(config, k))) > MATCH_TOL
    ]
    if bad:
        raise ModelMetadataError(
            "the SAPIE-CBF model was trained for a different safety geometry ("
            + "; ".join(bad) + "); retrain with `swarm train` for this configuration")
    warn = []
    for k in ("cbf_alpha", "a_min", "a_max", "omega_max", "v_min", "v_max", "cbf_brake_decel"):
        if k in safety and abs(float(safety[k]) - float(getattr(config, k))) > MATCH_TOL:
            warn.append(f"{k}: model trained with {safety[k]}, config {getattr(config, k)}")
    return warn


def check_model(config: Any, path: Path | None = None) -> tuple[dict[str, Any], list[str]]:
    """Everything about the model ``config`` names (or ``path``) that can be checked
    without running it: its metadata, both graphs' hashes, and the safety geometry it was
    trained for. Returns (metadata, warnings); raises ModelMetadataError."""
    path = Path(path) if path is not None else model_path(config)
    meta = read_metadata(metadata_path(path))
    # Both files, though only the run-time graph runs: a folder that mixes training runs
    # is an error, not a model.
    check_model_file(path, meta)
    check_model_file(runtime_path(path, meta), meta, meta["runtime"]["sha256"])
    return meta, check_config(meta, config)
