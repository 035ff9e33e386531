"""Append-only results file (JSON lines, fsync'd per record) so a tune resumes after Ctrl-C or a crash.

Line 1 is a header {"type": "header", "version", "evaluator", "space"}; each later line is one finished
evaluation {"type": "sample", "key", "params", "layout_seed", "feasible", "score", "metrics", "phase",
"wall_s"}. The key is the exact (params, layout_seed) pair, so a resumed run skips what is done.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from common.errors import UserError
from services.tuner.evaluator import SampleOutcome

FORMAT_VERSION = 1


class StoreError(UserError):
    """The results file cannot be used (message names the file and the problem)."""


def sample_key(params: Mapping[str, float], layout_seed: int) -> str:
    """Canonical key: JSON of the sorted params (floats round-trip exactly) and the layout seed."""
    return json.dumps([sorted((k, float(v)) for k, v in params.items()), int(layout_seed)])


@dataclass(frozen=True)
class StoredSample:
    key: str
    params: dict[str, float]
    layout_seed: int
    outcome: SampleOutcome
    phase: str


class ResultStore:
    """Results file under a run directory. Use ``open`` (reads what exists, then appends)."""

    def __init__(self, path: Path, header: dict[str, Any], records: dict[str, StoredSample], fh: TextIO):
        self.path = path
        self.header = header
        self.records = records
        self._fh = fh
        self.skipped_lines = 0

    @classmethod
    def open(cls, path: Path, evaluator: str, space: list[dict[str, Any]]) -> ResultStore:
        """Open or create ``path``. Raises StoreError if it was written for another evaluator/space."""
        header = {"type": "header", "version": FORMAT_VERSION, "evaluator": evaluator, "space": space}
        records: dict[str, StoredSample] = {}
        skipped = 0
        if path.exists() and path.stat().st_size > 0:
            with path.open("r", encoding="utf-8") as f:
                content = f.read()
            lines = content.splitlines()
            try:
                old = json.loads(lines[0])
            except json.JSONDecodeError as e:
                raise StoreError(f"{path}: first line is not a JSON header ({e.msg})") from e
            for key in ("version", "evaluator", "space"):
                if old.get(key) != header[key]:
                    raise StoreError(
                        f"{path}: written with a different {key} ({old.get(key)!r} != {header[key]!r}); "
                        "use a new --out directory or delete the file"
                    )
            good = [lines[0]]
            for line in lines[1:]:
                try:
                    rec = json.loads(line)
                    out = SampleOutcome(bool(rec["feasible"]), float(rec["score"]), dict(rec["metrics"]))
                    records[rec["key"]] = StoredSample(
                        rec["key"], dict(rec["params"]), int(rec["layout_seed"]), out, str(rec["phase"])
                    )
                    good.append(line)
                except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                    skipped += 1  # a line cut short by a hard kill: that sample is simply re-run
            if skipped or not content.endswith("\n"):
                # drop damaged lines (atomic rewrite) so every line of the file stays valid JSON
                tmp = path.with_name(path.name + ".tmp")
                with tmp.open("w", encoding="utf-8") as f:
                    f.write("\n".join(good) + "\n")
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, path)
            fh = path.open("a", encoding="utf-8")
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            fh = path.open("w", encoding="utf-8")
            fh.write(json.dumps(header) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        store = cls(path, header, records, fh)
        store.skipped_lines = skipped
        if skipped:
            print(
                f"warning: {path}: dropped {skipped} unreadable line(s); those samples re-run",
                file=sys.stderr,
            )
        return store

    def get(self, key: str) -> SampleOutcome | None:
        rec = self.records.get(key)
        return None if rec is None else rec.outcome

    def append(
        self, params: Mapping[str, float], layout_seed: int, outcome: SampleOutcome, phase: str, wall_s: float
    ) -> None:
        """Write one record and fsync it before returning (it survives Ctrl-C and power loss)."""
        key = sample_key(params, layout_seed)
        clean = {k: float(v) for k, v in params.items()}
        rec = {
            "type": "sample",
            "key": key,
            "params": clean,
            "layout_seed": int(layout_seed),
            "feasible": outcome.feasible,
            "score": outcome.score,
            "metrics": outcome.metrics,
            "phase": phase,
            "wall_s": wall_s,
        }
        self._fh.write(json.dumps(rec) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.records[key] = StoredSample(key, clean, int(layout_seed), outcome, phase)

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
