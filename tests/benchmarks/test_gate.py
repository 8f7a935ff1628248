"""The gate's arithmetic and rules on hand-made pytest-benchmark results (plain tests: they run in
the normal suite; the gate itself runs the real suite in .ci/gate-bench)."""

import json

import pytest

from tests.benchmarks import gate


def result(*benches, timer=gate.TIMER):
    """A pytest-benchmark json with (fullname, round times, calibration times) per benchmark."""
    return {"benchmarks": [{"fullname": n, "options": {"timer": timer.split(".")[-1]}, "stats": {"data": d},
                            "extra_info": {"calibration_s": c, "poses": 7}} for n, d, c in benches]}


def baseline(**ratios):
    return {"format": gate.FORMAT, "timer": gate.TIMER,
            "benchmarks": {n: {"ratio": r} for n, r in ratios.items()}}


def test_measures_pair_each_round_with_its_calibration():
    m = gate.measures(result(("a", [1.0, 4.0, 6.0, 9.0], [1.0, 2.0, 2.0, 1.0])))["a"]
    # ratios 1, 2, 3, 9: lower quartile 1 + 0.75 (2 - 1) (not the median 2.5, not 5 / 1.5)
    assert m.ratio == pytest.approx(1.75)
    assert (m.round_s, m.calibration_s, m.rounds) == (5.0, 1.5, 4)
    assert gate.measures(result(("b", [3.0], [2.0])))["b"].ratio == 1.5
    assert m.sizes == {"poses": 7}


def test_measures_refuse_other_timers_and_unpaired_rounds():
    with pytest.raises(gate.GateError, match="timed with perf_counter"):
        gate.measures(result(("a", [1.0], [1.0]), timer="time.perf_counter"))
    with pytest.raises(gate.GateError, match="no paired calibration"):
        gate.measures(result(("a", [1.0, 2.0], [1.0])))


def test_compare_rules():
    rows = gate.compare({"ok": 1.5, "slow": 1.51, "fast": 0.66, "new": 1.0},
                        {"ok": 1.0, "slow": 1.0, "fast": 1.0, "gone": 1.0}, 1.5)
    status = {r.name: r.status for r in rows}
    assert status == {"ok": "ok", "slow": "slower", "fast": "faster", "new": "new", "gone": "missing"}
    assert [r.name for r in gate.failed(rows)] == ["gone", "new", "slow"]
    assert {r.name: r.change for r in rows}["slow"] == pytest.approx(1.51)


def test_verdict_is_the_majority_of_up_to_three_runs():
    thr, base = 1.5, 2.0  # the limit is a ratio of 3.0
    assert gate.verdict([3.5], base, thr) is None
    assert gate.verdict([3.5, 3.1], base, thr) is True
    assert gate.verdict([3.5, 2.4], base, thr) is None
    assert gate.verdict([3.5, 2.4, 3.2], base, thr) is True
    assert gate.verdict([3.5, 2.4, 2.9], base, thr) is False
    assert gate.verdict([3.0, 3.0], base, thr) is False  # exactly at the limit is not above it
    assert gate.decided_ratio([3.5, 2.4, 3.2], base, thr) == 3.2
    assert gate.decided_ratio([3.5, 3.1], base, thr) == 3.1
    assert gate.decided_ratio([2.9, 2.1], base, thr) == 2.9


def test_main_on_a_saved_run(tmp_path, capsys):
    base = tmp_path / "baseline.json"
    base.write_text(json.dumps(baseline(a=1.0, b=2.0)))
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps(result(("a", [1.2] * 3, [1.0] * 3), ("b", [2.5] * 3, [1.0] * 3))))
    slow = tmp_path / "slow.json"
    slow.write_text(json.dumps(result(("a", [2.0] * 3, [1.0] * 3), ("b", [2.5] * 3, [1.0] * 3))))
    args = ["--baseline", str(base), "--out", str(tmp_path / "out")]
    assert gate.main(args + ["--compare", str(ok)]) == 0
    assert gate.main(args + ["--compare", str(slow)]) == 1
    err = capsys.readouterr().err
    assert "FAILED: a: 2.00x its baseline ratio (limit 1.5x), in its one run" in err
    assert gate.main(args + ["--compare", str(slow), "--threshold", "2.5"]) == 0


def test_main_bad_input(tmp_path, capsys):
    run = tmp_path / "run.json"
    run.write_text(json.dumps(result(("a", [1.0], [1.0]))))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert gate.main(["--baseline", str(bad), "--compare", str(run), "--out", str(tmp_path)]) == 2
    assert "cannot read the baseline" in capsys.readouterr().err
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**baseline(a=1.0), "timer": "time.perf_counter"}))
    assert gate.main(["--baseline", str(other), "--compare", str(run), "--out", str(tmp_path)]) == 2
    assert gate.main(["--threshold", "0.9", "--compare", str(run)]) == 2


def test_committed_baseline_describes_the_suite():
    """Every benchmark of the suite has a baseline entry and every entry a benchmark (by name)."""
    import ast
    from pathlib import Path

    base = gate.load_baseline(gate.BASELINE)
    names = set()
    for f in sorted(Path(gate.HERE).glob("test_bench_*.py")):
        tree = ast.parse(f.read_text())
        for node in tree.body:
            if isinstance(node, ast.FunctionDef) and node.name.startswith("test_"):
                names.add(f"tests/benchmarks/{f.name}::{node.name}")
    in_base = {k.split("[")[0] for k in base["benchmarks"]}
    assert in_base == names
    assert all(v["ratio"] > 0 for v in base["benchmarks"].values())
