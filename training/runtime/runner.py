"""One resumable stage runner for the commands that chain stages (``reproduce``, ``iterate``).

A :class:`StageRecord` is one JSON file (``stages.json``, ``iterate.json``) holding the settings the
run was started with and the outputs of every finished stage. :meth:`StageRecord.run` skips a stage
whose outputs are recorded, else runs it and records them atomically. The rules are the same for
every chained command:

- a stage's work is idempotent up to its record: a training stage resumes its run directory
  (:func:`train_stage`: a run interrupted before its first checkpoint starts over, one with a
  checkpoint continues), a collect stage passes a ``publish_key`` so a rerun finds the version it
  already published instead of collecting again, a fit replaces its own unfinished fit;
- a kill after the work and before the record (crash point ``stage:NAME``) reruns the work, which by
  the rule above gives the same outputs;
- a rerun with other settings than the recorded ones is refused, naming them.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from safelane.core.errors import ConfigError
from safelane.core.failpoints import crash_point
from safelane.core.fileio import write_text_atomic
from safelane.core.records import parse_record, read_json_file

T = TypeVar("T")


class StageRecord:
    """The record file of a chained run.

    Args:
        path: the JSON file.
        layout: the dataclass its content must parse as (strictly).
        settings_key: the top-level key holding the settings the run was started with.
        settings: this invocation's settings (must equal the recorded ones).
        hint: what to do when they differ (ends the refusal).
        sections: the other top-level keys and their empty values (``{"done": {}}``).
    """

    def __init__(self, path: Path, layout: type, settings_key: str, settings: dict[str, Any], hint: str,
                 sections: dict[str, Any]) -> None:
        import json
        from dataclasses import asdict

        settings = json.loads(json.dumps(settings))  # as recorded: tuples become lists
        self.path = Path(path)
        self.data: dict[str, Any] = {}
        if self.path.exists():
            raw = read_json_file(self.path, ConfigError, "stage record")
            self.data = asdict(parse_record(layout, raw, str(self.path), ConfigError))
        recorded = self.data.get(settings_key)
        if recorded is not None and recorded != settings:
            changed = sorted(k for k in settings.keys() | recorded.keys()
                             if recorded.get(k) != settings.get(k))
            raise ConfigError(f"{self.path.parent} was started with other settings "
                              f"({', '.join(changed)}); {hint}")
        self.data[settings_key] = settings
        for key, empty in sections.items():
            self.data.setdefault(key, empty)

    def run(self, section: dict[str, Any], name: str, work: Callable[[], Any],
            log: Callable[[str], None], label: str | None = None) -> Any:
        """``section[name]``, running ``work`` first unless it is recorded (then it is saved).

        Args:
            section: the dict of ``self.data`` this stage's outputs belong in.
            name: the stage (also its crash point, ``stage:NAME``).
            work: does the stage; returns its outputs (a dict gets ``wall_s`` added).
            log: progress lines.
            label: how the stage is named in the log (default ``name``).
        """
        label = label or name
        if name in section:
            log(f"[{label}] done before, skipped")
            return section[name]
        log(f"[{label}] running")
        start = time.perf_counter()
        outputs = work()
        crash_point(f"stage:{name}")
        wall = round(time.perf_counter() - start, 1)
        if isinstance(outputs, dict):
            outputs["wall_s"] = wall
        section[name] = outputs
        write_text_atomic(self.path, json.dumps(self.data, indent=2) + "\n")
        log(f"[{label}] finished in {wall:.0f} s")
        return outputs

    def run_typed(self, section: dict[str, Any], name: str, kind: type[T], work: Callable[[], T],
                  log: Callable[[str], None], label: str | None = None) -> T:
        """:meth:`run` for a stage whose outputs are the frozen dataclass ``kind``.

        The record holds its fields and ``wall_s``; a recorded stage's outputs come back as a ``kind``,
        validated strictly (a tampered record is one clear error).
        """
        recorded = self.run(section, name, lambda: {**dataclasses.asdict(work())}, log, label)
        fields = {k: v for k, v in recorded.items() if k != "wall_s"}
        return parse_record(kind, fields, f"{self.path}: stage {name}", ConfigError)


