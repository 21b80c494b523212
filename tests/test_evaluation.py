"""Scoring reconstructed markers against ground truth, on hand-built cases whose score is known."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from mocaptools.evaluation import MarkerScore, score_markers

T0_NS, PERIOD_NS = 1_700_000_000_000_000_000, 10_000_000            # 100 steps/s
N_STEPS, N_MARKERS = 4, 5


def truth_table(n_views=None) -> pd.DataFrame:
    """Five markers 0.5 m apart (so no point is near two of them) at four time steps, as truth_markers.csv."""
    rows = []
    for k in range(N_STEPS):
        for m in range(N_MARKERS):
            views = 4 if n_views is None else n_views[m]
            rows.append({"step": k, "time_ns": T0_NS + k * PERIOD_NS, "marker": f"m{m}",
                         "x": 0.5 * m + 0.01 * k, "y": 1.0, "z": 0.2 * k, "n_views": views})
    return pd.DataFrame(rows)


def markers_of(truth: pd.DataFrame, offset_m=(0.0, 0.0, 0.0)) -> pd.DataFrame:
    """The truth as a reconstruction would write it (columns time_ns, x, y, z), moved by ``offset_m``."""
    out = truth[["time_ns", "x", "y", "z"]].copy()
    out[["x", "y", "z"]] += np.asarray(offset_m)
    return out.reset_index(drop=True)


def test_the_truth_itself_scores_perfectly():
    truth = truth_table()
    score = score_markers(markers_of(truth), truth)
    assert score == MarkerScore(rmse_mm=0.0, recall=1.0, ghost_fraction=0.0, n_rows=20, n_truth_visible=20)


@pytest.mark.parametrize("offset_m", [(0.001, 0, 0), (0, -0.003, 0.004), (0.0042, 0.0011, -0.0023)])
def test_a_known_offset_is_the_rmse(offset_m):
    truth = truth_table()
    score = score_markers(markers_of(truth, offset_m), truth)
    assert score.rmse_mm == pytest.approx(1000 * math.dist(offset_m, (0, 0, 0)), rel=1e-9)
    assert (score.recall, score.ghost_fraction, score.n_rows) == (1.0, 0.0, 20)


def test_the_rmse_is_the_root_mean_square_of_the_errors():
    truth = truth_table()
    markers = markers_of(truth)
    errors_mm = np.arange(20) % 4 + 1.0                           # 1, 2, 3, 4 mm, five times each
    markers["y"] += errors_mm / 1000
    score = score_markers(markers, truth)
    assert score.rmse_mm == pytest.approx(math.sqrt((1 + 4 + 9 + 16) / 4), rel=1e-9)


def test_each_missing_marker_lowers_the_recall_by_one_over_n():
    truth = truth_table()
    markers = markers_of(truth, (0.002, 0, 0))
    for missing in range(1, 4):
        score = score_markers(markers.drop(index=[0, 7, 13][:missing]), truth)
        assert score.recall == pytest.approx(1 - missing / 20, abs=1e-12)
        assert score.n_rows == 20 - missing and score.ghost_fraction == 0.0
        assert score.rmse_mm == pytest.approx(2.0, rel=1e-9)      # the others as they were


def test_a_missing_step_lowers_the_recall_by_its_markers():
    truth = truth_table()
    markers = markers_of(truth)
    score = score_markers(markers[markers["time_ns"] != T0_NS + 2 * PERIOD_NS], truth)
    assert score.recall == pytest.approx(15 / 20, abs=1e-12) and score.n_rows == 15


def test_each_ghost_raises_the_ghost_fraction_by_one_over_m():
    truth = truth_table()
    markers = markers_of(truth, (0, 0, 0.001))
    ghosts = pd.DataFrame({"time_ns": [T0_NS, T0_NS + PERIOD_NS, T0_NS + 3 * PERIOD_NS],
                           "x": [0.25, 3.0, -1.0], "y": [1.0, 1.0, 2.0], "z": [0.0, 0.2, 0.6]})
    for n_ghosts in range(1, 4):
        score = score_markers(pd.concat([markers, ghosts[:n_ghosts]]).sort_values("time_ns"), truth)
        assert score.n_rows == 20 + n_ghosts
        assert score.ghost_fraction == pytest.approx(n_ghosts / (20 + n_ghosts), abs=1e-12)
        assert score.recall == 1.0 and score.rmse_mm == pytest.approx(1.0, rel=1e-9)   # ghosts are not errors


def test_a_point_beyond_the_radius_is_a_ghost_and_its_marker_missed():
    truth = truth_table()
    markers = markers_of(truth, (0.001, 0, 0))
    markers.loc[5, "x"] += 0.011                                 # 12 mm off: beyond 10 mm
    score = score_markers(markers, truth)
    assert score.ghost_fraction == pytest.approx(1 / 20) and score.recall == pytest.approx(19 / 20)
    assert score.rmse_mm == pytest.approx(1.0, rel=1e-9)
    wide = score_markers(markers, truth, radius_m=0.015)          # within a wider radius: matched
    assert wide.ghost_fraction == 0.0 and wide.recall == 1.0
    assert wide.rmse_mm == pytest.approx(math.sqrt((19 * 1 + 12**2) / 20), rel=1e-9)


def test_points_and_markers_are_paired_to_the_least_total_distance():
    """Two markers 6 mm apart: the point nearest to the second belongs to the first."""
    truth = pd.DataFrame({"time_ns": [T0_NS, T0_NS], "x": [0.0, 0.006], "y": [0.0, 0.0], "z": [0.0, 0.0],
                          "n_views": [3, 3]})
    markers = pd.DataFrame({"time_ns": [T0_NS, T0_NS], "x": [0.0035, 0.009], "y": [0.0, 0.0], "z": [0.0, 0.0]})
    score = score_markers(markers, truth)
    # pairs (3.5 mm to the first, 3 mm to the second), not greedy (2.5 mm to the second, 9 mm to the first)
    assert score.rmse_mm == pytest.approx(math.sqrt((3.5**2 + 3**2) / 2), rel=1e-9)
    assert (score.recall, score.ghost_fraction) == (1.0, 0.0)


def test_only_markers_seen_by_enough_cameras_count_for_the_recall():
    truth = truth_table(n_views=[4, 3, 3, 2, 0])                 # two of five seen by fewer than three
    all_found = score_markers(markers_of(truth, (0.001, 0, 0)), truth)
    assert all_found.n_truth_visible == 12 and all_found.recall == 1.0
    assert all_found.ghost_fraction == 0.0 and all_found.rmse_mm == pytest.approx(1.0)   # still matched
    markers = markers_of(truth)
    seen_by_three = markers[np.tile(np.arange(N_MARKERS) < 3, N_STEPS)]
    assert score_markers(seen_by_three, truth).recall == 1.0      # nothing visible is missing
    by_two = score_markers(seen_by_three, truth, min_views=2)
    assert by_two.n_truth_visible == 16 and by_two.recall == pytest.approx(12 / 16)
    assert math.isnan(score_markers(markers, truth, min_views=5).recall)     # no marker seen by five


def test_rows_are_paired_with_the_nearest_true_step():
    truth = truth_table()
    markers = markers_of(truth)
    jitter_ns = np.tile([-40_000, 25_000, 0, 49_000, -3_000], N_STEPS)    # tens of microseconds between cameras
    markers["time_ns"] += jitter_ns
    assert score_markers(markers, truth) == score_markers(markers_of(truth), truth)
    early = markers_of(truth)
    early["time_ns"] -= 3 * PERIOD_NS // 10                     # 3 ms early: still nearest their own step
    assert score_markers(early, truth).recall == 1.0
    late = markers_of(truth)
    late["time_ns"] += 7 * PERIOD_NS // 10                      # 7 ms late: nearest the next step (moved by 1 cm)
    score = score_markers(late, truth)
    assert score.recall == pytest.approx(5 / 20) and score.ghost_fraction == pytest.approx(15 / 20)   # but the last


def test_before_the_first_and_after_the_last_step_and_halfway_between():
    truth = truth_table()
    first = markers_of(truth[truth["step"] == 0])
    first["time_ns"] -= 5 * PERIOD_NS                          # long before the first step
    last = markers_of(truth[truth["step"] == N_STEPS - 1])
    last["time_ns"] += 5 * PERIOD_NS                           # long after the last
    score = score_markers(pd.concat([first, last]), truth)
    assert score.recall == pytest.approx(10 / 20) and score.ghost_fraction == 0.0
    halfway = markers_of(truth[truth["step"] == 1])
    halfway["time_ns"] += PERIOD_NS // 2                         # a tie goes to the earlier step
    score = score_markers(halfway, truth)
    assert score.ghost_fraction == 0.0 and score.recall == pytest.approx(5 / 20)


def test_filled_and_static_rows_are_left_out():
    truth = truth_table()
    markers = markers_of(truth)
    markers["filled"] = 0
    markers["static"] = 0
    extra = markers.iloc[:3].copy()
    extra[["x", "y", "z"]] += 1.0                                # far from every marker: ghosts, were they counted
    extra["filled"] = [1, 0, 1]
    extra["static"] = [0, 1, 1]
    dropped = markers.index[[2, 9]]
    markers.loc[dropped, "filled"] = 1                          # two true ones filled in a gap: not measured
    score = score_markers(pd.concat([markers, extra], ignore_index=True), truth)
    assert score.n_rows == 18 and score.ghost_fraction == 0.0 and score.recall == pytest.approx(18 / 20)


def test_nothing_reconstructed_and_nothing_to_see():
    truth = truth_table()
    empty = score_markers(markers_of(truth).iloc[:0], truth)
    assert (empty.n_rows, empty.ghost_fraction, empty.recall) == (0, 0.0, 0.0) and math.isnan(empty.rmse_mm)
    unseen = truth_table(n_views=[2] * N_MARKERS)
    score = score_markers(markers_of(unseen), unseen)
    assert score.n_truth_visible == 0 and math.isnan(score.recall) and score.rmse_mm == 0.0


def test_a_single_true_step():
    truth = truth_table()
    one = truth[truth["step"] == 0]
    markers = markers_of(one, (0.0, 0.002, 0.0))
    markers["time_ns"] += 30_000
    score = score_markers(markers, one)
    assert (score.recall, score.ghost_fraction) == (1.0, 0.0) and score.rmse_mm == pytest.approx(2.0)


def test_the_score_reads_as_one_line():
    score = MarkerScore(rmse_mm=0.8123, recall=0.95238, ghost_fraction=0.000125, n_rows=8000, n_truth_visible=20)
    assert str(score) == ("RMSE 0.812 mm, recall 95.24 % of the true positions seen by enough cameras, "
                          "ghosts 0.013 % of 8000 rows")
