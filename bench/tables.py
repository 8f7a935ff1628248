"""The three tables of a run folder: their schemas, derived from the record dataclasses of
``explore.episode`` and ``explore.metrics``, and the rows built from those records by column name.

* ``steps``: one row per (map_size, trial, policy, step): the step's ``StepMetrics`` (every field,
  in its order) and the estimated and true pose.
* ``decisions``: one row per (map_size, trial, policy, decision).
* ``trials``: one row per (map_size, trial, policy), failed trials included: the
  ``EpisodeSummary`` fields and ``final_<metric>`` for every ``StepMetrics`` field the summary
  does not already hold (``distance``).

A new metric is a new ``StepMetrics`` field: it becomes a ``steps`` column and a ``final_`` column of
``trials`` with no change here. Rows are dicts keyed by column name; ``columns`` turns them into
the column lists a ``pyarrow`` table is made of.
"""

from __future__ import annotations

import typing
from dataclasses import fields
from typing import Any

import numpy as np
import pyarrow as pa

from explore.metrics import StepMetrics
from explore.records import DecisionRecord, EpisodeSummary, StepRecord

KEY_FIELDS: tuple[tuple[str, pa.DataType], ...] = (("map_size", pa.float64()), ("trial", pa.int64()),
                                                   ("policy", pa.string()))
KEY_NAMES = tuple(name for name, _ in KEY_FIELDS)
_ARROW = {int: pa.int64(), float: pa.float64(), str: pa.string()}


def _fields_of(cls: type, skip: frozenset[str] = frozenset()) -> list[tuple[str, type]]:
    hints = typing.get_type_hints(cls)
    return [(f.name, hints[f.name]) for f in fields(cls) if f.name not in skip and hints[f.name] in _ARROW]


#: The metric columns: every ``StepMetrics`` field, with its Python type (int or float).
METRIC_FIELDS: tuple[tuple[str, type], ...] = tuple(_fields_of(StepMetrics))
METRICS = tuple(name for name, _ in METRIC_FIELDS)
POSE_COLUMNS = ("x", "y", "theta", "true_x", "true_y", "true_theta")
#: ``EpisodeSummary`` fields of the trials table (``policy`` is part of the key, ``final`` is spread).
SUMMARY_FIELDS: tuple[tuple[str, type], ...] = tuple(_fields_of(EpisodeSummary, frozenset({"policy"})))

STEPS_SCHEMA = pa.schema(list(KEY_FIELDS) + [
    ("step", pa.int64()), ("phase", pa.string()), ("decision", pa.int64()),
    *[(name, _ARROW[tp]) for name, tp in METRIC_FIELDS],
    *[(name, pa.float64()) for name in POSE_COLUMNS],
])
DECISIONS_SCHEMA = pa.schema(list(KEY_FIELDS) + [
    ("decision", pa.int64()), ("step", pa.int64()), ("decision_time_s", pa.float64()),
    ("n_candidates", pa.int64()), ("chosen", pa.int64()), ("chosen_score", pa.float64()),
    ("goal_x", pa.float64()), ("goal_y", pa.float64()), ("n_commands", pa.int64()),
    ("candidate_x", pa.list_(pa.float64())), ("candidate_y", pa.list_(pa.float64())),
    ("scores", pa.list_(pa.float64())),
    ("timings", pa.map_(pa.string(), pa.float64())),
])
_SUMMARY_NAMES = frozenset(name for name, _ in SUMMARY_FIELDS)
_SUMMARY_ORDER = ("reason", "steps", "decisions", "distance", "wall_time_s")
TRIALS_SCHEMA = pa.schema(list(KEY_FIELDS) + [
    ("profile", pa.string()), ("seed", pa.int64()), ("status", pa.string()),
    *[(name, _ARROW[tp]) for name, tp in SUMMARY_FIELDS if name in _SUMMARY_ORDER],
    ("record_time_s", pa.float64()),
    *[(name, _ARROW[tp]) for name, tp in SUMMARY_FIELDS if name not in _SUMMARY_ORDER],
    *[(f"final_{name}", _ARROW[tp]) for name, tp in METRIC_FIELDS if name not in _SUMMARY_NAMES],
    ("error", pa.string()), ("rrd", pa.string()),
])
TABLES = {"steps": STEPS_SCHEMA, "decisions": DECISIONS_SCHEMA, "trials": TRIALS_SCHEMA}
#: The row order of each table (after the key).
ORDER = {"steps": "step", "decisions": "decision", "trials": None}
#: Columns that are wall-clock measurements: they differ between two runs of the same request.
WALL_CLOCK_COLUMNS = frozenset({"decision_time_s", "timings", "wall_time_s", "record_time_s"})


def conform(table: pa.Table, schema: pa.Schema, columns: list[str] | None = None) -> pa.Table:
    """``table`` with the columns of ``schema`` (or just ``columns``), in its order: a column that a
    table from an older version lacks (a metric added since) is filled with nulls, so old run folders
    still report and resume."""
    names = columns if columns is not None else schema.names
    arrays = [table.column(n).cast(schema.field(n).type) if n in table.column_names
              else pa.nulls(table.num_rows, schema.field(n).type) for n in names]
    return pa.Table.from_arrays(arrays, schema=pa.schema([schema.field(n) for n in names]))


def _plain(tp: type, value: Any) -> Any:
    return tp(value)


def metric_values(m: StepMetrics, prefix: str = "") -> dict[str, Any]:
    """Every metric by column name (``prefix`` + field name), as a plain int or float."""
    return {prefix + name: _plain(tp, getattr(m, name)) for name, tp in METRIC_FIELDS}


def step_row(r: StepRecord) -> dict[str, Any]:
    p, t = r.poses[-1], r.true_pose
    return {"step": int(r.step), "phase": r.phase, "decision": int(r.decision), **metric_values(r.metrics),
            "x": float(p[0]), "y": float(p[1]), "theta": float(p[2]),
            "true_x": float(t[0]), "true_y": float(t[1]), "true_theta": float(t[2])}


def decision_row(r: DecisionRecord) -> dict[str, Any]:
    scores = np.asarray(r.scores, dtype=float)
    k = int(r.candidates.shape[0])
    return {"decision": int(r.decision), "step": int(r.step), "decision_time_s": float(r.time_s),
            "n_candidates": k, "chosen": int(r.choice),
            "chosen_score": float(scores[r.choice]) if 0 <= r.choice < k else float("nan"),
            "goal_x": float(r.goal[0]), "goal_y": float(r.goal[1]), "n_commands": int(len(r.commands)),
            "candidate_x": [float(v) for v in r.candidates[:, 0]],
            "candidate_y": [float(v) for v in r.candidates[:, 1]],
            "scores": [float(v) for v in scores],
            "timings": sorted((str(name), float(v)) for name, v in r.timings.items())}


def summary_values(s: EpisodeSummary) -> dict[str, Any]:
    """The trials-table values of a finished episode, by column name."""
    finals = {k: v for k, v in metric_values(s.final, "final_").items() if k[len("final_"):] not in _SUMMARY_NAMES}
    return {**{name: _plain(tp, getattr(s, name)) for name, tp in SUMMARY_FIELDS}, **finals}


def columns(rows: list[dict[str, Any]], schema: pa.Schema, key: dict[str, Any]) -> dict[str, list]:
    """Column lists of ``schema`` from rows keyed by column name; the key columns from ``key``."""
    n = len(rows)
    cols: dict[str, list] = {name: [key[name]] * n for name in KEY_NAMES}
    for name in schema.names[len(KEY_NAMES):]:
        cols[name] = [row[name] for row in rows]
    return cols


class RowCollector:
    """Episode observer that keeps the step and decision rows of one trial (``key``: its map size,
    trial index and policy)."""

    def __init__(self, key: dict[str, Any]) -> None:
        self.key = key
        self.steps: list[dict[str, Any]] = []
        self.decisions: list[dict[str, Any]] = []

    def on_start(self, start: Any) -> None:
        pass

    def on_step(self, r: StepRecord) -> None:
        self.steps.append(step_row(r))

    def on_decision(self, r: DecisionRecord) -> None:
        self.decisions.append(decision_row(r))

    def on_end(self, summary: EpisodeSummary) -> None:
        pass

    def steps_columns(self) -> dict[str, list]:
        return columns(self.steps, STEPS_SCHEMA, self.key)

    def decision_columns(self) -> dict[str, list]:
        return columns(self.decisions, DECISIONS_SCHEMA, self.key)
