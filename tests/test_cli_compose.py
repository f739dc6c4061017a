"""The labelled side-by-side image (labels drawn by Pillow)."""
import numpy as np
import pytest

from jaxdenoise.compose import compose


def test_compose_layout_and_labels():
    a = np.zeros((16, 20, 3), np.uint8)
    b = np.full((16, 20, 3), 200, np.uint8)
    out = compose([("noisy", a), (["atrous", "relMSE 0.01"], b), ("ref", b)], columns=2,
                  min_width=40, gap=4)
    # 20 px tiles are doubled to 40; two columns, two rows, each with a two-line label
    label_h = 2 * (11 + 4) + 4
    assert out.shape == (2 * (32 + label_h + 4) + 4, 2 * (40 + 4) + 4, 3)
    assert np.all(out[4:36, 4:44] == 0) and np.all(out[4:36, 48:88] == 200)
    first, second = (out[36 + 15 * k:36 + 15 * (k + 1), 48:88] for k in (0, 1))
    assert (first > 128).any() and (second > 128).any()  # both lines of the label drawn
    empty = out[36 + 15:36 + label_h, 4:44]  # "noisy" has one line: the second stays dark
    assert (empty == 32).all()
    assert not np.array_equal(compose([("a", a)]), compose([("b", a)]))  # the text differs
    with pytest.raises(ValueError, match="share one"):
        compose([("a", a), ("b", b[:8])])


def test_long_labels_are_cut_to_the_tile():
    a = np.zeros((8, 8, 3), np.uint8)
    out = compose([("x" * 200, a), ("y", a)], columns=2, min_width=8, gap=2)
    gap_column = out[8 + 2:, 2 + 8:2 + 8 + 2]  # between the tiles: no text spills into it
    assert (gap_column == 32).all()
