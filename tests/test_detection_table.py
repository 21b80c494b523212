"""The frame check the detection modules share."""

import numpy as np
import pytest

from mocaptools.detection.background import estimate_background
from mocaptools.detection.table import check_image
from mocaptools.errors import ShapeError


def test_check_image_passes_contiguous_frames_and_copies_views():
    image = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert check_image(image) is image
    view = image[:, ::2]
    out = check_image(view)
    assert out.flags.c_contiguous and not np.shares_memory(out, image)
    np.testing.assert_array_equal(out, view)


@pytest.mark.parametrize("bad, match", [
    ([[0, 1], [2, 3]], r"numpy array.*got list"),
    (np.zeros((4, 4, 3), np.uint8), r"shape \(h, w\).*got \(4, 4, 3\)"),
    (np.zeros((4, 4), np.int16), r"dtype uint8.*got int16"),
    (np.zeros((0, 4), np.uint8), r"at least one pixel.*\(0, 4\)"),
])
def test_check_image_says_what_is_wrong(bad, match):
    with pytest.raises(ShapeError, match=match):
        check_image(bad)
    with pytest.raises(ShapeError, match=match):
        estimate_background(bad)
