"""What a frozen predictor's metadata must hold, and its sha256 sidecar: checks that need no torch.

:mod:`.artifact` (the safetensors artifact, torch) and :mod:`.onnx_runtime` (its ONNX export,
onnxruntime only) validate their metadata and sidecars with the same functions, so an artifact and its
export are held to one contract.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

from safelane.core.definitions import ACTION_NAMES, FEATURE_NAMES
from safelane.core.errors import SafelaneError
from safelane.core.fileio import read_bounded
from safelane.core.records import DuplicateKeyError, loads_json, require_type, value_problem
from safelane.rl.highway.config import HighwayConfig

from .config import PredictorConfig

FORMAT_VERSION: Final = 1
"""Version of the artifact layout; a newer one is refused."""

METADATA_KEY: Final = "safelane.predictor"
"""Key of the JSON metadata in the safetensors header (and in an ONNX export's metadata)."""

class ArtifactError(SafelaneError):
    """A predictor artifact is missing, tampered with, not safetensors, or does not fit the env."""


def environment_expectations(config: HighwayConfig) -> dict[str, Any]:
    """What an environment requires of a predictor's metadata beyond the feature and action names.

    ``risk_rule`` (the rule the labels of a risk head came from) is checked only for artifacts that
    have a risk head.
    """
    return {"dt_s": config.dt_s, "sensing_range_m": config.sensing_range_m, "risk_rule": risk_rule_of(config)}


def sidecar_text(path: Path, digest: str) -> str:
    """The sidecar to write before ``path`` is replaced by a file of ``digest``.

    It names both digests, so whichever file a kill leaves at ``path`` verifies.
    """
    old = _recorded_digests(Path(f"{path}.sha256")) if path.is_file() else []
    return "".join(f"{d}  {path.name}\n" for d in [digest, *old[:1]])


def verified_digest(path: Path) -> str:
    """``path``'s sha256, refused unless its ``.sha256`` sidecar records it (an artifact, an ONNX export)."""
    sidecar = Path(f"{path}.sha256")
    if not sidecar.is_file():
        raise ArtifactError(f"{path}: no recorded sha256 ({sidecar.name} is missing); refusing to load")
    from safelane.core.fileio import sha256_file

    digest = sha256_file(path)
    if digest not in _recorded_digests(sidecar):
        raise ArtifactError(f"{path} does not match its recorded sha256 (tampered with or truncated)")
    return digest


def replace_with_sidecar(path: Path, write: Callable[[str], None]) -> str:
    """Create ``path`` by ``write(tmp)`` with its ``.sha256`` sidecar: a kill anywhere leaves one that loads.

    After ``write`` (which may refuse by raising: nothing is then written) the sidecar records both the
    old and the new digest, then the file is renamed into place, then the sidecar names the new digest
    only. Returns that digest.
    """
    from safelane.core.fileio import replace_atomically, sha256_file, write_text_atomic

    sidecar, digest = Path(f"{path}.sha256"), []

    def staged(tmp: str) -> None:
        write(tmp)
        digest.append(sha256_file(tmp))
        write_text_atomic(sidecar, sidecar_text(path, digest[0]))

    replace_atomically(path, staged)
    write_text_atomic(sidecar, f"{digest[0]}  {path.name}\n")
    return digest[0]


def metadata_from_json(raw: str, path: Path) -> Any:
    """The predictor metadata a file carries as JSON text; ArtifactError on duplicate keys or bad JSON."""
    try:
        return loads_json(raw)
    except DuplicateKeyError as exc:
        raise ArtifactError(f"{path}: predictor metadata has a {exc}") from None
    except (json.JSONDecodeError, RecursionError):
        raise ArtifactError(f"{path}: predictor metadata is not valid JSON") from None


def _recorded_digests(sidecar: Path) -> list[str]:
    """The hex digests a sidecar records (``sha256sum`` lines); [] unless every line is one."""
    try:
        raw = read_bounded(sidecar, 1024)
        if raw is None:
            return []
        lines = raw.decode("ascii").splitlines()
    except (OSError, UnicodeDecodeError):
        return []
    records = [re.fullmatch(r"([0-9a-f]{64})(  \S+)?", line) for line in lines]

    if not records or not all(records):
        return []
    return [m.group(1) for m in records]


_REQUIRED: Final = {"format_version": int, "cell": str, "hidden": int, "layers": int, "history": int,
                    "horizon": int, "feature_names": list, "action_names": list,
                    "sensing_range_m": (int, float), "dt_s": (int, float)}


def _validate(meta: Any, path: Path) -> None:
    if not isinstance(meta, dict):
        raise ArtifactError(f"{path}: predictor metadata must be a JSON object")
    problem = value_problem(meta)
    if problem:
        raise ArtifactError(f"{path}: metadata {problem}")
    for key, kind in _REQUIRED.items():
        if key not in meta:
            raise ArtifactError(f"{path}: metadata lacks {key!r}")
        if not isinstance(meta[key], kind) or isinstance(meta[key], bool):
            raise ArtifactError(f"{path}: metadata {key!r} has the wrong type")
    if meta["format_version"] > FORMAT_VERSION:
        raise ArtifactError(f"{path}: artifact format {meta['format_version']} is newer than this safelane "
                            f"reads ({FORMAT_VERSION})")
    if meta["feature_names"] != list(FEATURE_NAMES):
        raise ArtifactError(f"{path}: feature names do not match the environment's 20 indicators")
    if meta["action_names"] != list(ACTION_NAMES):
        raise ArtifactError(f"{path}: action names do not match the environment's action set")
    modes = meta.get("modes", 1)
    if not isinstance(modes, int) or isinstance(modes, bool):
        raise ArtifactError(f"{path}: metadata 'modes' has the wrong type")
    try:
        PredictorConfig(meta["cell"], meta["hidden"], meta["layers"], meta["history"], meta["horizon"],
                        modes=modes)
    except SafelaneError as exc:
        raise ArtifactError(f"{path}: metadata {exc}") from None
    for key in ("dt_s", "sensing_range_m"):
        if not 0 < meta[key] < float("inf"):
            raise ArtifactError(f"{path}: metadata {key!r} must be finite and > 0")
    fit = meta.get("fit")
    if isinstance(fit, dict) and any(fit.get(k, meta[k]) != meta[k] for k in ("history", "horizon")):
        raise ArtifactError(f"{path}: metadata history/horizon differ from the fit that made it")
    _validate_optional(meta, path)


_OPTIONAL: Final = {"dataset": str, "dataset_manifest_sha256": str, "split_seed": int, "split": list,
                    "split_datasets": dict,
                    "metrics": dict, "fit": dict, "parent_artifact": (dict, type(None)), "risk_head": bool,
                    "risk_rule": dict, "risk_threshold": dict, "per_action_risk": bool, "per_action": dict}


RISK_RULE_KEYS: Final = ("front_time_s", "front_gap_m")
"""The rule a risk head was trained to predict (its labels), recorded in ``risk_rule``."""


def risk_rule_of(config: HighwayConfig) -> dict[str, float]:
    """The ``risk_rule`` metadata of an environment's static rule."""
    return {"front_time_s": float(config.rule.front_time_s), "front_gap_m": float(config.rule.front_gap_m)}


def _positive_numbers(value: Any, keys: tuple[str, ...]) -> bool:
    return isinstance(value, dict) and all(
        isinstance(value.get(k), int | float) and not isinstance(value.get(k), bool)
        and 0 < value[k] < float("inf") for k in keys)


def _validate_optional(meta: dict[str, Any], path: Path) -> None:
    """Types and ranges of the metadata that reports and lineage read."""
    for key, kind in _OPTIONAL.items():
        if key in meta:
            require_type(meta[key], kind, f"{path}: metadata {key!r}", ArtifactError)
    if (meta.get("risk_head") or meta.get("per_action_risk")) and \
            not _positive_numbers(meta.get("risk_rule"), RISK_RULE_KEYS):
        raise ArtifactError(f"{path}: a risk head needs metadata 'risk_rule' with positive "
                            f"{' and '.join(RISK_RULE_KEYS)}")
    threshold = meta.get("risk_threshold")
    if threshold is not None and not (meta.get("risk_head") and _threshold_ok(threshold)):
        raise ArtifactError(f"{path}: metadata 'risk_threshold' needs a risk head, a precision_target in "
                            "(0, 1] and a threshold in [0, 1] or null")
    per_action = meta.get("per_action")
    if per_action is not None and not (meta.get("per_action_risk") and per_action.get("labels") in
                                       ("counterfactual", "executed")
                                       and _threshold_ok(per_action.get("threshold_record", {}))):
        raise ArtifactError(f"{path}: metadata 'per_action' needs a per-action head, labels counterfactual "
                            "or executed, and a threshold_record like risk_threshold's")
    if "split_seed" in meta and meta["split_seed"] < 0:
        raise ArtifactError(f"{path}: metadata 'split_seed' must be >= 0")
    split = meta.get("split")
    if split is not None and (len(split) != 3 or not all(
            isinstance(f, int | float) and not isinstance(f, bool) and 0 <= f <= 1 for f in split)
            or abs(sum(split) - 1) > 1e-6):
        raise ArtifactError(f"{path}: metadata 'split' must be three fractions summing to 1")
    given = meta.get("split_datasets")
    if given is not None and (set(given) != {"train", "val", "test"}
                              or not all(isinstance(v, str) for v in given.values())):
        raise ArtifactError(f"{path}: metadata 'split_datasets' must name the train, val and test versions")
    parent = meta.get("parent_artifact")
    if parent is not None:
        for key in ("path", "sha256"):
            require_type(parent.get(key), str, f"{path}: metadata parent_artifact.{key}", ArtifactError)


def _threshold_ok(record: dict[str, Any]) -> bool:
    def number(v: Any) -> bool:
        return isinstance(v, int | float) and not isinstance(v, bool)

    target, value = record.get("precision_target"), record.get("threshold", "missing")
    return number(target) and 0 < target <= 1 and (value is None or (number(value) and 0 <= value <= 1))


def _require(meta: dict[str, Any], path: Path | None, expect: dict[str, Any]) -> None:
    for key, value in expect.items():
        if key == "risk_rule" and not (meta.get("risk_head") or meta.get("per_action_risk")):
            continue
        if meta.get(key) != value:
            raise ArtifactError(f"{path}: {key} is {meta.get(key)!r} in the artifact but the environment "
                                f"needs {value!r}")


def check_windows(states: Any, actions: Any, history: int) -> None:
    """ArtifactError unless ``states`` are ``(n, history, 20)`` and ``actions`` ``(n, history)``."""
    import numpy as np

    if np.ndim(states) != 3 or np.shape(states)[1:] != (history, len(FEATURE_NAMES)) \
            or np.shape(actions) != np.shape(states)[:2]:
        raise ArtifactError(f"predict needs states (n, {history}, {len(FEATURE_NAMES)}) and actions "
                            f"(n, {history}), got {np.shape(states)} and {np.shape(actions)}")


class RecordedThresholds:
    """What a frozen predictor's metadata records of its heads' thresholds (an artifact, its export)."""

    metadata: dict[str, Any]

    @property
    def risk_threshold(self) -> dict[str, Any] | None:
        """The risk head's recorded flag threshold of ``P(violation within k)``, if any.

        Chosen at fit time for a stated precision on the validation split: ``threshold`` (None if no
        threshold reached it), ``precision_target``, and the precision and recall it gave there.
        """
        return self.metadata.get("risk_threshold")

    @property
    def action_risk_labels(self) -> str | None:
        """What the per-action head was trained on (None without the head).

        ``counterfactual``: the version's oracle labels of every candidate, the executed action's
        outcome on unlabelled rows; ``executed``: the executed action's outcome only.
        """
        record = self.metadata.get("per_action")
        return record.get("labels") if isinstance(record, dict) else None

    @property
    def action_risk_threshold(self) -> dict[str, Any] | None:
        """The per-action head's recorded flag threshold of the executed action's risk, if any.

        Chosen at fit time by :attr:`risk_threshold`'s rule on the executed action (``threshold`` None
        where none reached the precision), with the precision and recall it gave on validation.
        """
        record = self.metadata.get("per_action")
        return record.get("threshold_record") if isinstance(record, dict) else None
