"""Detection average precision of instance masks (eval.segmentation), on hand-worked cases."""
import json

import numpy as np
import pytest

from cellpose6d.errors import InputError
from cellpose6d.eval.segmentation import GTMask, SegCounts, average_precision, match_frame
from cellpose6d.types import Instance


def _box(u0, v0, u1, v1, shape=(20, 40)):
    m = np.zeros(shape, bool)
    m[v0:v1, u0:u1] = True
    return m


def test_average_precision_by_hand():
    # ranks TP, FP, TP of 2 parts: precision 1 up to recall 0.5, then 2/3 -> (51 + 50 * 2/3) / 101
    assert average_precision([0.9, 0.8, 0.7], [1, 0, 1], 2) == pytest.approx((51 + 50 * 2 / 3) / 101)
    # the ranking is by confidence, not by the order given
    assert average_precision([0.7, 0.8, 0.9], [1, 0, 1], 2) == pytest.approx((51 + 50 * 2 / 3) / 101)
    # a false positive first: precision 1/2 at recall 1/2 and 2/3 at 1 -> envelope 2/3 everywhere
    assert average_precision([0.9, 0.8, 0.7], [0, 1, 1], 2) == pytest.approx(2 / 3)
    # half the parts never found: recall 0.5 is the last point reached (51 of 101)
    assert average_precision([0.9], [1], 2) == pytest.approx(51 / 101)
    # an ignored detection (it matched a part not required) neither helps nor hurts
    assert average_precision([0.9, 0.8], [-1, 1], 1) == 1.0
    assert average_precision([], [], 1) == 0.0
    with pytest.raises(InputError):
        average_precision([0.5], [1], 0)
    with pytest.raises(InputError):
        average_precision([0.5, 0.4], [1], 1)


def test_match_frame_ap_thresholds_classes_and_ignored_parts():
    a, b = _box(0, 0, 10, 10), _box(20, 0, 30, 10)
    hidden = _box(0, 12, 10, 20)
    gt = [GTMask(a, "nut"), GTMask(b, "ring"), GTMask(hidden, "nut", visib_fract=0.1)]
    pred = [
        Instance(_box(0, 0, 10, 6), ["nut"], score=0.9),                       # IoU 0.6 with a
        Instance(b.copy(), ["nut", "ring"], obj_probs=[0.6, 0.4], score=1.0),  # right mask, wrong class
        Instance(hidden.copy(), ["nut"], score=0.5),                            # the unrequired part: ignored
    ]
    c = match_frame(pred, gt)
    assert c.n_required_class == {"nut": 1, "ring": 1}
    s = c.summary()
    # nut: the first prediction is a TP at t = 0.50, 0.55, 0.60 (IoU 0.6), then a FP; the ring's
    # part is never claimed by its class; the 'nut' on the ring is a FP; the hidden match ignored
    nut = np.mean([1.0] * 3 + [0.0] * 7)
    assert s["ap50"] == pytest.approx((1.0 + 0.0) / 2)
    assert s["ap"] == pytest.approx((nut + 0.0) / 2)
    # class-agnostic at 0.5: ranks 0.9 (a, TP), 0.6 (b, TP), 0.5 (ignored) -> 1
    assert s["ap50_agnostic"] == pytest.approx(1.0)
    # the counts survive the JSON round trip of the profiler's frame records, and add up
    d = json.loads(json.dumps(c.__dict__))
    tot = SegCounts()
    tot.add(SegCounts(**d))
    tot.add(match_frame(pred, gt))
    assert tot.n_required_class == {"nut": 2, "ring": 2}
    assert tot.summary()["ap50"] == pytest.approx(s["ap50"])


def test_no_required_parts_gives_nan_ap():
    s = match_frame([Instance(_box(0, 0, 5, 5), ["nut"])], []).summary()
    assert np.isnan(s["ap"]) and np.isnan(s["ap50"]) and np.isnan(s["ap50_agnostic"])
