"""The labelled side-by-side image (built-in bitmap font, no dependency)."""
import numpy as np
import pytest

from jaxdenoise.compose import compose, text_image


def test_text_image_draws_known_glyphs():
    one = text_image("1")
    assert one.shape == (7, 6) and one[:, :5].any() and not one[:, 5].any()
    assert np.array_equal(text_image("a"), text_image("A"))           # upper-cased
    assert np.array_equal(text_image("\u00e9"), text_image("?"))     # unknown -> '?'
    assert text_image("ab", scale=2).shape == (14, 24)
    assert not np.array_equal(text_image("0"), text_image("8"))


def test_compose_layout_and_labels():
    a = np.zeros((16, 20, 3), np.uint8)
    b = np.full((16, 20, 3), 200, np.uint8)
    out = compose([("noisy", a), (["atrous", "relMSE 0.01"], b), ("ref", b)], columns=2,
                  min_width=40, gap=4)
    # 20 px tiles are doubled to 40; two columns, two rows, each with a two-line label
    label_h = 2 * 9 + 2
    assert out.shape == (2 * (32 + label_h + 4) + 4, 2 * (40 + 4) + 4, 3)
    assert np.all(out[4:36, 4:44] == 0) and np.all(out[4:36, 48:88] == 200)
    text = out[36:36 + label_h, 48:88]
    assert (text == 255).any()                 # the label is drawn
    assert not (out[36:36 + label_h, 4:44] == 255).all()
    with pytest.raises(ValueError, match="share one"):
        compose([("a", a), ("b", b[:8])])
