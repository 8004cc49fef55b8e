"""Scoring on tiny hand-made cases whose answers are worked out below, and bad input."""

import numpy as np
import pytest

from lidarplace.evaluation.protocols import ProtocolError, get_protocol, parse_overrides
from lidarplace.evaluation.retrieval import RetrievalError, cosine_top_k, precomputed_search, rerank_search
from lidarplace.evaluation.scoring import (
    EvaluationError,
    Session,
    evaluate_across_sessions,
    evaluate_session_pairs,
    evaluate_within_sequence,
    one_percent_k,
)


def unit(degrees):
    """2-D unit descriptors at the given angles: cosine distance of two is 1 - cos(angle between them)."""
    radians = np.radians(np.atleast_1d(degrees))
    return np.stack([np.cos(radians), np.sin(radians)], axis=1).astype(np.float32)


def angle_for(distance):
    """The angle whose cosine distance from 0 degrees is `distance`."""
    return np.degrees(np.arccos(1 - distance))


def loop_closure_case(x4=110.0):
    """Six frames on the x axis under kitti-logg3d (3 m positive, 20 m band, 30 s exclusion).

    frame  t   x    database (t <= t_q - 30)   top-1 (cosine distance)   truth
    0      0   0    -                         -                          not a query
    1      10  100  -                         -                          not a query
    2      30  1    {0}                       0 (0.1005), 1 m: correct    revisit
    3      35  50   {0}                       0 (0.5005), 50 m: wrong     no positive
    4      40  x4   {0, 1}                    1 (0.2005), x4 - 100 m      no positive
    5      40  102  {0, 1}                    0 (0.3005), 102 m: wrong    revisit (frame 1 at 2 m)
    """
    times = np.array([0, 10, 30, 35, 40, 40], dtype=float)
    positions = np.zeros((6, 3))
    positions[:, 0] = [0, 100, 1, 50, x4, 102]
    angles = [0, 90, angle_for(0.1005), -angle_for(0.5005), 90 + angle_for(0.2005), -angle_for(0.3005)]
    return unit(angles), positions, times


def test_loop_closure_metrics_by_hand():
    descriptors, positions, times = loop_closure_case()
    result = evaluate_within_sequence(descriptors, positions, times, get_protocol("kitti-logg3d"))
    assert result["num_queries"] == 4 and result["num_with_positive"] == 2
    # recall@1: frame 2 hit, frame 5 missed; frame 5's second candidate (frame 1, 2 m) is a hit.
    assert result["recall_at_1"] == 0.5
    assert result["recall_at_n"][:3] == [0.5, 1.0, 1.0]
    assert result["mrr"] == pytest.approx((1 + 1 / 2) / 2)
    # Thresholds above 0.1005 predict frame 2 (TP, F1 = 2/3 with frame 5 an FN); above 0.2005 frame 4 is
    # ignored (10 m, inside the band); above 0.3005 frame 5 becomes an FP (P 1/2, R 1, F1 = 2/3 again);
    # above 0.5005 frame 3 too (F1 = 1/2). The first best point is the grid's first threshold above 0.1005.
    assert result["max_f1"] == pytest.approx(2 / 3)
    assert (result["f1_precision"], result["f1_recall"]) == (1.0, 0.5)
    assert result["f1_threshold"] == pytest.approx(0.101)
    assert result["f1_counts"] == {"tp": 1, "fp": 0, "tn": 2, "fn": 1}
    queries = result["queries"]
    assert queries["query_id"].tolist() == [2, 3, 4, 5]
    assert queries["top1_id"].tolist() == [0, 0, 1, 0]
    assert queries["true_distance"].tolist() == pytest.approx([1, 50, 10, 102])
    assert queries["outcome"].tolist() == ["TP", "TN", "TN", "FN"]


def precision_at(result, threshold):
    curve = result["pr_curve"]
    return curve["precision"][np.argmin(np.abs(curve["thresholds"] - threshold))]


@pytest.mark.parametrize(("x4", "overrides", "precision"), [
    (110.0, {}, 1.0),  # 10 m: inside the 3-20 m band, neither TP nor FP
    (120.0, {}, 1.0),  # 20 m: the band includes its upper edge
    (120.5, {}, 0.5),  # 20.5 m: an FP
    (110.0, {"ignore_radius": "none"}, 0.5),  # no band: any wrong match is an FP
])
def test_ignore_band(x4, overrides, precision):
    descriptors, positions, times = loop_closure_case(x4)
    result = evaluate_within_sequence(descriptors, positions, times, get_protocol("kitti-logg3d", overrides))
    # At threshold 0.25 frames 2 (TP) and 4 (top-1 at x4 - 100 m) are predicted.
    assert precision_at(result, 0.25) == precision


def test_time_exclusion_boundary():
    descriptors, positions, times = loop_closure_case()
    # One second longer exclusion: frame 2 (t = 30) stops being a query and frames 4, 5 lose frame 1 (t = 10).
    result = evaluate_within_sequence(descriptors, positions, times,
                                      get_protocol("kitti-logg3d", {"time_exclusion": 31}))
    assert result["queries"]["query_id"].tolist() == [3, 4, 5]
    assert result["queries"]["top1_id"].tolist() == [0, 0, 0]
    assert result["num_with_positive"] == 0 and result["recall_at_1"] is None
    assert result["max_f1"] == 0.0 and result["f1_threshold"] is None


def test_strict_radius_of_wildplaces_intra():
    descriptors, positions, times = loop_closure_case()
    positions[2, 0] = 3.0  # frame 2 exactly 3 m from frame 0: a positive under <= 3, not under < 3
    overrides = {"time_exclusion": 30, "position_dims": 3}
    assert evaluate_within_sequence(descriptors, positions, times,
                                    get_protocol("kitti-logg3d"))["queries"]["outcome"][0] == "TP"
    strict = evaluate_within_sequence(descriptors, positions, times, get_protocol("wildplaces-intra", overrides))
    assert strict["num_with_positive"] == 1  # only frame 5 remains a revisit
    assert strict["queries"]["has_positive"].tolist() == [False, False, False, True]


def retrieval_case(db_size):
    """A query at the origin whose only positive (database row 0) is the third nearest in descriptor space."""
    database = np.zeros((db_size, 4), np.float32)
    database[:, 2] = 1  # far from the query in descriptor space (distance 1)
    database[:3, :2] = unit([20, 0, 10])
    database[:3, 2] = 0
    db_positions = np.zeros((db_size, 2))
    db_positions[:, 0] = 100 * np.arange(db_size)
    query = np.array([[1, 0, 0, 0]], np.float32)
    return database, db_positions, query, np.zeros((1, 2))


@pytest.mark.parametrize(("db_size", "cut", "hit"), [
    (50, 1, False),  # round(0.5) = 0 -> at least 1
    (150, 2, False),  # round(1.5) = 2
    (250, 2, False),  # round(2.5) = 2: Python rounds half to even
    (349, 3, True),
    (350, 4, True),  # round(3.5) = 4
])
def test_one_percent_cut_off(db_size, cut, hit):
    assert one_percent_k(db_size) == cut
    result = evaluate_across_sessions(*retrieval_case(db_size), get_protocol("pnv"))
    assert result["one_percent_k"] == cut
    assert result["recall_at_1_percent"] == float(hit)
    assert result["recall_at_n"][:3] == [0.0, 0.0, 1.0]
    assert result["mrr"] == pytest.approx(1 / 3)


def test_ties_go_to_the_lower_database_row():
    database = np.array([[1, 0], [1, 0], [0, 1]], np.float32)
    query = np.array([[1, 0]], np.float32)
    db_positions = np.array([[100.0, 0], [0, 0], [200, 0]])
    result = evaluate_across_sessions(database, db_positions, query, np.zeros((1, 2)), get_protocol("pnv"))
    assert result["queries"]["top1_id"].tolist() == [0]
    assert result["recall_at_n"][:2] == [0.0, 1.0]


def test_top_k_shares_tied_values_out_to_the_lowest_rows():
    database = np.tile(np.array([[1, 0]], np.float32), (40, 1))
    database[[3, 17]] = [0, 1]  # two rows farther than the 38 tied ones
    ids, distances = cosine_top_k(np.array([[1, 0]], np.float32), database, 25)
    assert ids[0].tolist() == [r for r in range(40) if r not in (3, 17)][:25]
    assert distances[0].tolist() == [0.0] * 25
    limited, _ = cosine_top_k(np.array([[1, 0]], np.float32), database, 25, limits=np.array([5]))
    assert limited[0].tolist() == [0, 1, 2, 4, 3] + [-1] * 20


def test_queries_without_positives_are_skipped():
    database = unit([0, 90])
    db_positions = np.array([[0.0, 0], [1000, 0]])
    query = unit([0, 90, 45])
    query_positions = np.array([[10.0, 0], [500, 0], [1010, 0]])  # query 1 has nothing within 25 m
    result = evaluate_across_sessions(database, db_positions, query, query_positions, get_protocol("pnv"))
    assert result["num_queries"] == 3 and result["num_with_positive"] == 2
    # query 0 -> row 0 (hit); query 2 at 45 degrees ties rows 0 and 1 and gets row 0 (miss, then hit at 2).
    assert result["recall_at_n"][:2] == [0.5, 1.0]
    assert result["queries"]["has_positive"].tolist() == [True, False, True]


def test_pairs_average_unweighted():
    # a: frames at x = 0 and 5; b: frames at x = 0 and 500. Descriptors e1, e2 in both.
    a = Session("a", unit([0, 90]), np.array([[0.0, 0], [5, 0]]))
    b = Session("b", unit([0, 90]), np.array([[0.0, 0], [500, 0]]))
    far = Session("far", unit([0, 90]), np.array([[5000.0, 0], [6000, 0]]))
    result = evaluate_session_pairs([a, b], get_protocol("pnv"))
    by_pair = {(p["database"], p["query"]): p for p in result["pairs"]}
    # db a / query b: b0 -> a0 hit, b1 has no positive: recall@1 = 1 over one query.
    assert by_pair["a", "b"]["recall_at_1"] == 1.0 and by_pair["a", "b"]["num_with_positive"] == 1
    # db b / query a: a0 -> b0 hit, a1 -> b1 (495 m) miss then b0: recall@1 = 1/2 over two queries.
    assert by_pair["b", "a"]["recall_at_1"] == 0.5 and by_pair["b", "a"]["recall_at_n"][1] == 1.0
    assert result["recall_at_1"] == 0.75  # (1 + 1/2) / 2, not the query-weighted 2/3
    assert result["recall_at_1_percent"] == 0.75  # one_percent_k(2) = 1
    assert result["mrr"] == pytest.approx((1 + 0.75) / 2)
    with_far = evaluate_session_pairs([a, b, far], get_protocol("pnv"))
    assert len(with_far["pairs"]) == 6
    assert sorted(map(tuple, with_far["skipped_pairs"])) == [("a", "far"), ("b", "far"), ("far", "a"),
                                                              ("far", "b")]
    assert with_far["recall_at_1"] == 0.75
    only = evaluate_session_pairs([a, b], get_protocol("pnv"), pairs=[(1, 0)])
    assert [(p["database"], p["query"]) for p in only["pairs"]] == [("b", "a")]


def test_precomputed_search_reproduces_default_and_is_checked():
    descriptors, positions, times = loop_closure_case()
    protocol = get_protocol("kitti-logg3d", {"num_recall": 2})
    default = evaluate_within_sequence(descriptors, positions, times, protocol)
    distances = 1.0 - descriptors.astype(np.float64) @ descriptors.T.astype(np.float64)
    ids = np.argsort(distances, axis=1, kind="stable")
    search = precomputed_search(ids, np.take_along_axis(distances, ids, axis=1))
    again = evaluate_within_sequence(descriptors, positions, times, protocol, search)
    for key in ("recall_at_n", "max_f1", "f1_threshold", "mrr", "f1_counts"):
        assert again[key] == default[key]
    # Only the two nearest candidates: frame 4 may retrieve rows 0 and 1, but its two nearest are itself and 1.
    short = precomputed_search(ids[:, :2], np.take_along_axis(distances, ids, axis=1)[:, :2])
    with pytest.raises(RetrievalError, match="precompute more candidates"):
        evaluate_within_sequence(descriptors, positions, times, protocol, short)


def test_rerank_search_orders_cosine_candidates_by_the_exact_distance():
    database = unit([0, 10, 20, 90])
    search = rerank_search(unit([0]), database, num_candidates=3, exact_distance=lambda row, rows: 10.0 - rows)
    ids, distances = search(0, np.arange(4), 1)
    assert ids.tolist() == [2] and distances.tolist() == [8.0]  # row 3 is not among the 3 cosine candidates
    assert search(0, np.arange(2), 1)[0].tolist() == [1]  # only rows 0 and 1 are old enough
    assert search(0, np.arange(4), 4)[0].tolist() == [3, 2, 1, 0]  # the pool grows to the k asked for


def test_search_answers_are_checked():
    descriptors, positions, times = loop_closure_case()
    protocol = get_protocol("kitti-logg3d", {"num_recall": 1})

    def peeks_at_the_future(row, allowed, k):
        return np.array([row]), np.array([0.0])

    with pytest.raises(RetrievalError, match="outside the allowed rows"):
        evaluate_within_sequence(descriptors, positions, times, protocol, peeks_at_the_future)
    with pytest.raises(RetrievalError, match="expected 1 of each"):
        evaluate_within_sequence(descriptors, positions, times, protocol,
                                 lambda row, allowed, k: (np.array([], int), np.array([])))


def test_bad_descriptors():
    descriptors, positions, times = loop_closure_case()
    protocol = get_protocol("kitti-logg3d")
    with pytest.raises(EvaluationError, match="5 descriptors for 6 frames"):
        evaluate_within_sequence(descriptors[:5], positions, times, protocol)
    nan = descriptors.copy()
    nan[3, 0] = np.nan
    with pytest.raises(EvaluationError, match="NaN or infinite values .first at frame 3"):
        evaluate_within_sequence(nan, positions, times, protocol)
    with pytest.raises(EvaluationError, match="not L2-normalised"):
        evaluate_within_sequence(descriptors * 2, positions, times, protocol)
    with pytest.raises(EvaluationError, match="0 database and 2 query frames"):
        evaluate_across_sessions(np.zeros((0, 2), np.float32), np.zeros((0, 2)), unit([0, 1]), positions[:2],
                                 get_protocol("pnv"))
    with pytest.raises(EvaluationError, match="same encoder"):
        evaluate_across_sessions(unit([0, 1]), positions[:2], np.eye(3, dtype=np.float32), positions[:3],
                                 get_protocol("pnv"))


def test_bad_protocols_and_kinds():
    with pytest.raises(ProtocolError, match="unknown protocol 'kitti'; expected one of pnv, "):
        get_protocol("kitti")
    with pytest.raises(ProtocolError, match="unknown protocol field.*'radius'"):
        get_protocol("pnv", {"radius": 5})
    with pytest.raises(ProtocolError, match="positive_radius"):
        get_protocol("pnv", {"positive_radius": "far"})
    with pytest.raises(ProtocolError, match="no ignore band, time exclusion or query start"):
        get_protocol("pnv", {"time_exclusion": 30})
    with pytest.raises(ProtocolError, match="expected FIELD=VALUE"):
        parse_overrides(["positive_radius"])
    assert get_protocol("pnv", parse_overrides(["positive_radius=5"])).positive_radius == 5.0
    descriptors, positions, times = loop_closure_case()
    with pytest.raises(ValueError, match="expected a within-sequence one"):
        evaluate_within_sequence(descriptors, positions, times, get_protocol("pnv"))
    with pytest.raises(EvaluationError, match="has no queries"):
        evaluate_within_sequence(descriptors, positions, times / 10, get_protocol("kitti-logg3d"))


def test_presets_match_the_design_table():
    expected = {  # radius, strict, dims, ignore band, exclusion
        "pnv": (25, False, 2, None, 0),
        "wildplaces-inter": (3, False, 2, None, 0),
        "kitti-logg3d": (3, False, 3, 20, 30),
        "mulran-logg3d": (3, False, 3, 20, 90),
        "wildplaces-intra": (3, True, 2, None, 600),
    }
    for name, values in expected.items():
        p = get_protocol(name)
        assert (p.positive_radius, p.strict_radius, p.position_dims, p.ignore_radius, p.time_exclusion) == values
        assert (p.num_recall, p.num_thresholds, p.threshold_max) == (25, 1000, 1.0)
