"""The three tables of a run folder: their schemas, derived from the record dataclasses of
``explore.episode`` and ``explore.metrics``, and the rows built from those records by column name.

* ``steps``: one row per (map_size, trial, policy, step): the step's ``StepMetrics`` (every field,
  in its order) and the estimated and true pose.
* ``decisions``: one row per (map_size, trial, policy, decision).
* ``trials``: one row per (map_size, trial, policy), failed trials included: the
  ``EpisodeSummary`` fields and ``final_<metric>`` for every ``StepMetrics`` field the summary
  does not already hold (``distance``).

A new metric is a new ``StepMetrics`` field: it becomes a ``steps`` column and a ``final_`` column of
``trials`` (its unit and description go in ``METRIC_DOCS``, a test checks every column has both).
Every field of the three schemas carries ``unit`` and ``description`` in its Parquet field metadata
(``column_docs`` reads them back; docs/metrics.md is the same text). Rows are dicts keyed by column
name; ``columns`` turns them into the column lists a ``pyarrow`` table is made of.
"""

from __future__ import annotations

import json
import typing
from collections.abc import Mapping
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


def _column_type(hint: Any) -> Any:
    """The Python type of a column: a ``Literal`` of strings (a status, a reason) is a string column."""
    if typing.get_origin(hint) is typing.Literal:
        kinds = {type(v) for v in typing.get_args(hint)}
        return kinds.pop() if len(kinds) == 1 else hint
    return hint


def _fields_of(cls: type, skip: frozenset[str] = frozenset()) -> list[tuple[str, type]]:
    hints = {k: _column_type(v) for k, v in typing.get_type_hints(cls).items()}
    return [(f.name, hints[f.name]) for f in fields(cls) if f.name not in skip and hints[f.name] in _ARROW]


#: The metric columns: every ``StepMetrics`` field, with its Python type (int or float).
METRIC_FIELDS: tuple[tuple[str, type], ...] = tuple(_fields_of(StepMetrics))
METRICS = tuple(name for name, _ in METRIC_FIELDS)
POSE_COLUMNS = ("x", "y", "theta", "true_x", "true_y", "true_theta")
#: ``EpisodeSummary`` fields of the trials table (``policy`` is part of the key, ``final`` is spread).
SUMMARY_FIELDS: tuple[tuple[str, type], ...] = tuple(_fields_of(EpisodeSummary, frozenset({"policy"})))

#: Unit and one-line description of every metric column (docs/metrics.md has the definitions).
METRIC_DOCS: dict[str, tuple[str, str]] = {
    "distance": ("m", "distance driven so far: sum of the translation of every executed command"),
    "explored": ("fraction", "inner cells with p < 0.49 or p > 0.6 over all inner cells; the trial ends above 0.85"),
    "map_entropy": ("nats", "the lab code's map entropy: only the -p ln p half of the binary entropy, summed over "
                            "all cells, minus 1/2 ln 2 per border cell (quirk Q6); not the binary entropy, see "
                            "map_entropy_true"),
    "map_entropy_true": ("nats", "binary entropy of the occupancy probabilities summed over the inner cells"),
    "landmark_error": ("m", "mean over all true landmarks of the estimate error; an unmapped landmark costs sigma0"),
    "landmark_uncertainty": ("m^2", "mean over all true landmarks of the marginal covariance trace; an unmapped "
                                    "landmark counts 2 sigma0^2"),
    "max_pose_uncertainty": ("m^2 + rad^2", "max over the trajectory of the trace of the 3x3 pose marginal (Q18)"),
    "n_landmarks_mapped": ("count", "landmarks with at least one measurement"),
    "trajectory_error": ("m", "RMSE of the online position estimates so far against the true positions (ATE)"),
}
_KEY_DOCS = {
    "map_size": ("m", "side L of the square environment E"),
    "trial": ("-", "trial index within the map size: every policy of one index sees the same world and noise"),
    "policy": ("-", "the policy's name in the request (an alias names its setting)"),
}
_STEP_DOCS = {
    "step": ("-", "pose index of the step: 1-4 the initial scan, policy steps from 5"),
    "phase": ("-", "scan or policy"),
    "decision": ("-", "index of the decision whose plan the step executes, -1 in the scan"),
    "x": ("m", "estimated x of the robot after the step (the online estimate)"),
    "y": ("m", "estimated y of the robot after the step"),
    "theta": ("rad", "estimated heading after the step"),
    "true_x": ("m", "true x of the robot after the step"),
    "true_y": ("m", "true y of the robot after the step"),
    "true_theta": ("rad", "true heading after the step"),
}
_DECISION_DOCS = {
    "decision": ("-", "index of the decision within its trial, from 0"),
    "step": ("-", "steps executed before the decision (its pose index)"),
    "decision_time_s": ("s", "wall time of the policy's decide call alone (not planning or driving)"),
    "n_candidates": ("count", "frontier candidates K offered to the policy"),
    "chosen": ("-", "index of the chosen candidate; -1 for a frontier cell outside the candidate set"),
    "chosen_score": ("policy's", "the policy's score of the chosen candidate; NaN when chosen is -1"),
    "goal_x": ("m", "x of the goal the plan drives to"),
    "goal_y": ("m", "y of the goal the plan drives to"),
    "n_commands": ("count", "commands of the straight-line plan (executed until it ends or the trial does)"),
    "candidate_x": ("m", "x of each candidate (K,), candidate 0 the frontier nearest the robot"),
    "candidate_y": ("m", "y of each candidate (K,)"),
    "scores": ("policy's", "the policy's score of each candidate (K,), higher is better"),
    "timings": ("s", "named parts of the decision time the policy reports (e.g. graph_s, forward_s)"),
    "extras": ("JSON", "the policy's Decision.extras as a JSON object (arrays as lists); {} when none"),
}
_TRIAL_DOCS = {
    "profile": ("-", "constants profile: paper or lab"),
    "seed": ("-", "root seed of the run"),
    "status": ("-", "done or failed"),
    "reason": ("-", "why the trial ended: explored, max_steps or no_frontier"),
    "steps": ("count", "steps executed, the initial scan included"),
    "decisions": ("count", "decisions taken"),
    "wall_time_s": ("s", "wall time of the episode (simulation, SLAM and decisions)"),
    "record_time_s": ("s", "wall time spent writing the recording"),
    "world_attempt": ("-", "world redraws before one mapped a landmark in its initial scan (0 usually)"),
    "qr_fallback_step": ("step", "the step at which iSAM2's Cholesky failed and the step was redone with QR "
                                 "(kept for the rest of the trial); -1 when it never happened"),
    "error": ("-", "why a failed trial failed; null when done"),
    "rrd": ("-", "the recording's path in the run folder; null without one"),
}
_FINAL_DOCS = {f"final_{k}": (u, f"at the last step: {d}") for k, (u, d) in METRIC_DOCS.items()}
_DOCS = {"steps": {**_KEY_DOCS, **_STEP_DOCS, **METRIC_DOCS}, "decisions": {**_KEY_DOCS, **_DECISION_DOCS},
         "trials": {**_KEY_DOCS, **_TRIAL_DOCS, "distance": METRIC_DOCS["distance"], **_FINAL_DOCS}}


def _documented(table: str, schema: pa.Schema) -> pa.Schema:
    """``schema`` with ``unit`` and ``description`` in every field's metadata."""
    docs = _DOCS[table]
    missing = [f.name for f in schema if f.name not in docs]
    if missing:  # a new record field must say what it is: its unit and description live here
        raise TypeError(f"{table}.parquet column(s) {', '.join(missing)} have no unit and description "
                        "in bench/tables.py")
    return pa.schema([f.with_metadata({"unit": docs[f.name][0], "description": docs[f.name][1]}) for f in schema])


def column_docs(schema: pa.Schema) -> dict[str, tuple[str, str]]:
    """(unit, description) of every column, read from the field metadata of ``schema`` (e.g.
    ``pyarrow.parquet.read_schema(path)``); a column without metadata gives ("", "")."""
    out = {}
    for f in schema:
        m = f.metadata or {}
        out[f.name] = (m.get(b"unit", b"").decode(), m.get(b"description", b"").decode())
    return out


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
    ("extras", pa.string()),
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
STEPS_SCHEMA, DECISIONS_SCHEMA, TRIALS_SCHEMA = (_documented(t, s) for t, s in (
    ("steps", STEPS_SCHEMA), ("decisions", DECISIONS_SCHEMA), ("trials", TRIALS_SCHEMA)))
TABLES = {"steps": STEPS_SCHEMA, "decisions": DECISIONS_SCHEMA, "trials": TRIALS_SCHEMA}
#: The most bytes one decision's extras may take as JSON (docs/policies.md).
EXTRAS_LIMIT_BYTES = 32 * 1024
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


def _json_value(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def extras_json(extras: Mapping[str, Any]) -> str:
    """A decision's ``extras`` as compact JSON text (numpy arrays as lists, numpy scalars as numbers;
    NaN and infinities as JSON's NaN / Infinity tokens, which Python and pandas read). ValueError
    when a value is not JSON-serialisable or the text is over ``EXTRAS_LIMIT_BYTES``."""
    try:
        text = json.dumps(dict(extras), default=_json_value, separators=(",", ":"))
    except (TypeError, ValueError) as e:
        raise ValueError(f"Decision.extras must hold JSON-serialisable values (numbers, strings, lists, "
                         f"dicts, numpy arrays): {e}") from None
    if len(text.encode()) > EXTRAS_LIMIT_BYTES:
        raise ValueError(f"Decision.extras is {len(text.encode())} bytes as JSON, over the limit of "
                         f"{EXTRAS_LIMIT_BYTES} bytes per decision (bench.tables.EXTRAS_LIMIT_BYTES)")
    return text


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
            "timings": sorted((str(name), float(v)) for name, v in r.timings.items()),
            "extras": extras_json(r.extras)}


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
