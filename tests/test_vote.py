import numpy as np
import pytest

from placerec.inference.vote import vote, vote_weights

LABELS = np.array(["a", "a", "b", "b", "c"], dtype=object)
XY = np.array([[0, 0], [2, 0], [10, 0], [12, 0], [50, 50]], dtype=np.float64)


def test_hand_computed_inverse_distance_vote():
    # L2 distances 1, 2, 0.5 -> weights 1, 0.5, 2: b wins with 2 / 3.5
    ids = np.array([0, 1, 2])
    dist = np.array([1.0, 4.0, 0.25])
    a = vote(ids, dist, LABELS, XY)
    assert a.label == "b"
    assert np.isclose(a.confidence, 2 / 3.5, atol=1e-5)
    assert (a.x, a.y) == (10.0, 0.0)
    assert not a.unknown


def test_position_is_weighted_mean_of_winners():
    ids = np.array([0, 1, 4])
    dist = np.array([1.0, 4.0, 0.01])  # a: 1 + 0.5; c: 10
    a = vote(ids, dist, LABELS, XY, weighting="uniform")
    assert a.label == "a"  # two uniform votes beat one
    assert np.isclose(a.x, 1.0) and np.isclose(a.confidence, 2 / 3)
    b = vote(np.array([0, 1]), np.array([1.0, 4.0]), LABELS, XY)
    assert np.isclose(b.x, (0 * 1 + 2 * 0.5) / 1.5, atol=1e-5)


def test_ties_break_to_the_best_ranked_label():
    ids = np.array([2, 0])
    dist = np.array([1.0, 1.0])
    assert vote(ids, dist, LABELS, XY).label == "b"
    assert vote(ids[::-1], dist, LABELS, XY).label == "a"


def test_padding_and_threshold():
    a = vote(np.array([3, -1, -1]), np.array([0.04, np.inf, np.inf]), LABELS, XY)
    assert a.label == "b" and a.confidence == 1.0
    none = vote(np.array([-1, -1]), np.array([np.inf, np.inf]), LABELS, XY)
    assert none.label is None and none.unknown and none.confidence == 0
    far = vote(np.array([0]), np.array([4.0]), LABELS, XY, threshold=1.5)
    assert far.unknown and far.label is None
    near = vote(np.array([0]), np.array([1.0]), LABELS, XY, threshold=1.5)
    assert not near.unknown and near.label == "a"
    # a re-ranked list (its order by local matches, not by distance): the nearest of them decides, not the first
    # (bug: the first's distance compared, so a query near a known place was called unknown)
    reranked = vote(np.array([0, 3]), np.array([4.0, 1.0]), LABELS, XY, threshold=1.5)
    assert not reranked.unknown


def test_softmax_weights():
    w = vote_weights(np.array([0.0, 1.0, 4.0]), "softmax", temperature=1.0)
    assert np.allclose(w, np.exp([0, -1, -2]))


def test_given_weights_replace_the_distances():
    """A re-ranked index votes by its candidates' local matches (bug: the weights ignored, the distances used)."""
    by_distance = vote(np.array([0, 3, 4]), np.array([0.25, 0.36, 0.36]), LABELS, XY)
    by_matches = vote(np.array([0, 3, 4]), np.array([0.25, 0.36, 0.36]), LABELS, XY, weights=np.array([90.0, 5, 5]))
    assert by_matches.label == str(LABELS[0]) and by_matches.confidence == pytest.approx(0.9)
    assert by_distance.confidence < 0.5
