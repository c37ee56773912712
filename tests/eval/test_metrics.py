"""The paper's metrics on hand-made per-frame error arrays."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sibcl_fg.eval.metrics import (
    axis_stats,
    metrics_dict,
    print_table,
    recall,
    table_header,
    table_row,
    threshold_key,
)

ISSUE_KEYS = ["n_frames", "n_failed", "lateral", "longitudinal", "yaw", "runtime_ms"]


def test_threshold_keys():
    assert [threshold_key(t) for t in (0.25, 0.5, 1.0, 2.0, 4)] == ["0.25", "0.5", "1", "2", "4"]


def test_recall_is_inclusive_and_uses_absolute_values():
    e = np.array([-0.25, 0.2, 0.6, -1.5, 3.0])
    assert recall(e, 0.25) == pytest.approx(40.0)  # |-0.25| <= 0.25 counts
    assert recall(e, 0.5) == pytest.approx(40.0)
    assert recall(e, 1.0) == pytest.approx(60.0)
    assert recall(e, 2.0) == pytest.approx(80.0)
    assert recall([], 1.0) == 0.0


def test_axis_stats_median_p90():
    e = np.array([1.0, -2.0, 3.0, -4.0])
    s = axis_stats(e, (1.0, 2.0, 4.0))
    assert s["median"] == pytest.approx(2.5)
    assert s["mean"] == pytest.approx(2.5)
    assert s["p90"] == pytest.approx(np.percentile([1, 2, 3, 4], 90))
    assert s["max"] == pytest.approx(4.0)
    assert s["recall"] == {"1": 25.0, "2": 50.0, "4": 100.0}


def test_non_finite_errors_count_as_misses():
    s = axis_stats([0.1, float("nan"), 0.3], (0.25, 0.5))
    assert s["median"] == pytest.approx(0.3)  # nan -> inf: above every finite error
    assert s["recall"]["0.25"] == pytest.approx(100 / 3)
    assert s["recall"]["0.5"] == pytest.approx(200 / 3)
    assert s["max"] is None  # inf is not JSON: None
    assert s["p90"] is None


def test_metrics_dict_exact_shape_and_values():
    lat = [0.1, -0.3, 0.7, 1.5, -2.5]
    lon = [0.2, 0.4, -0.6, 0.9, 5.0]
    yaw = [0.5, -1.5, 3.0, -6.0, 0.1]
    failed = [False, False, True, False, True]
    m = metrics_dict(
        lat,
        lon,
        yaw,
        failed=failed,
        gafe_ms=[10, 20, 30, 40, 50],
        lm_ms=[1, 2, 3, 4, 5],
        init_lateral=[5, -5, 6, 7, 8],
        init_longitudinal=[9, 9, 9, 9, 9],
        init_yaw_deg=[30, 20, 10, 5, 1],
    )
    assert list(m)[:6] == ISSUE_KEYS
    assert m["n_frames"] == 5 and m["n_failed"] == 2
    assert set(m["lateral"]) == {"median", "recall"}
    assert list(m["lateral"]["recall"]) == ["0.25", "0.5", "1", "2"]
    assert list(m["longitudinal"]["recall"]) == ["0.25", "0.5", "1", "2"]
    assert list(m["yaw"]["recall"]) == ["1", "2", "4"]
    assert set(m["runtime_ms"]) == {"gafe", "lm"}
    assert m["lateral"]["median"] == pytest.approx(0.7)
    assert m["lateral"]["recall"] == {"0.25": 20.0, "0.5": 40.0, "1": 60.0, "2": 80.0}
    assert m["longitudinal"]["median"] == pytest.approx(0.6)
    assert m["longitudinal"]["recall"] == {"0.25": 20.0, "0.5": 40.0, "1": 80.0, "2": 80.0}
    assert m["yaw"]["median"] == pytest.approx(1.5)
    assert m["yaw"]["recall"] == {"1": 40.0, "2": 60.0, "4": 80.0}
    assert m["runtime_ms"] == {"gafe": pytest.approx(30.0), "lm": pytest.approx(3.0)}
    # extras under other keys
    assert m["p90"]["lateral"] == pytest.approx(np.percentile(np.abs(lat), 90))
    assert m["initial"]["lateral"]["median"] == pytest.approx(6.0)
    assert m["initial"]["longitudinal"]["recall"]["2"] == 0.0
    ratio = np.percentile([5, 5, 6, 7, 8], 90) / np.percentile(np.abs(lat), 90)
    assert m["improvement_p90"]["lateral"] == pytest.approx(ratio)
    json.dumps(m, allow_nan=False)  # strict JSON


def test_metrics_dict_without_optional_inputs_and_empty():
    m = metrics_dict([0.1], [0.2], [0.3])
    assert m["n_failed"] == 0
    assert m["runtime_ms"] == {"gafe": None, "lm": None}
    assert "initial" not in m
    e = metrics_dict([], [], [], failed=[])
    assert e["n_frames"] == 0 and e["lateral"]["median"] is None
    assert e["yaw"]["recall"] == {"1": 0.0, "2": 0.0, "4": 0.0}
    json.dumps(e, allow_nan=False)
    with pytest.raises(ValueError, match="differ in length"):
        metrics_dict([0.1, 0.2], [0.1], [0.1, 0.2])
    with pytest.raises(ValueError, match="failed"):
        metrics_dict([0.1], [0.1], [0.1], failed=[True, False])


def test_table_row_order_and_rich_table():
    m = metrics_dict([0.1, 0.3, 0.6, 1.5], [0.2, 0.4, 0.9, 3.0], [0.5, 1.5, 3.0, 6.0])
    row = table_row(m, "ours")
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == "ours"
    lat = [f"{m['lateral']['median']:.2f}"] + [
        f"{m['lateral']['recall'][k]:.2f}" for k in ("0.25", "0.5", "1", "2")
    ]
    lon = [f"{m['longitudinal']['median']:.2f}"] + [
        f"{m['longitudinal']['recall'][k]:.2f}" for k in ("0.25", "0.5", "1", "2")
    ]
    yaw = [f"{m['yaw']['median']:.2f}"] + [f"{m['yaw']['recall'][k]:.2f}" for k in ("1", "2", "4")]
    assert cells[1:] == lat + lon + yaw
    header = table_header().splitlines()[0]
    assert len(header.strip("|").split("|")) == len(cells)
    assert math.isclose(float(cells[1]), 0.45)
    table = print_table({"ours": m})
    assert table.row_count == 1 and len(table.columns) == len(cells)
