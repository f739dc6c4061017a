"""Side-by-side comparison images with text labels, numpy only (a built-in 5x7 bitmap font).

``compose([(label_lines, rgb_u8), ...])`` lays 8-bit tiles out in a grid, enlarges small ones
by an integer factor (nearest neighbour, so pixels stay visible) and writes each tile's label
under it. Text is upper-cased: the font has capitals, digits and a little punctuation.
"""

from __future__ import annotations

import numpy as np

__all__ = ["compose", "text_image"]

# 5x7 glyphs after the HD44780 character ROM, one 5-bit row per word, top row first.
_FONT_ROWS = {
    "A": "01110 10001 10001 10001 11111 10001 10001", "B": "11110 10001 10001 11110 10001 10001 11110",
    "C": "01110 10001 10000 10000 10000 10001 01110", "D": "11100 10010 10001 10001 10001 10010 11100",
    "E": "11111 10000 10000 11110 10000 10000 11111", "F": "11111 10000 10000 11110 10000 10000 10000",
    "G": "01110 10001 10000 10111 10001 10001 01111", "H": "10001 10001 10001 11111 10001 10001 10001",
    "I": "01110 00100 00100 00100 00100 00100 01110", "J": "00111 00010 00010 00010 00010 10010 01100",
    "K": "10001 10010 10100 11000 10100 10010 10001", "L": "10000 10000 10000 10000 10000 10000 11111",
    "M": "10001 11011 10101 10101 10001 10001 10001", "N": "10001 10001 11001 10101 10011 10001 10001",
    "O": "01110 10001 10001 10001 10001 10001 01110", "P": "11110 10001 10001 11110 10000 10000 10000",
    "Q": "01110 10001 10001 10001 10101 10010 01101", "R": "11110 10001 10001 11110 10100 10010 10001",
    "S": "01111 10000 10000 01110 00001 00001 11110", "T": "11111 00100 00100 00100 00100 00100 00100",
    "U": "10001 10001 10001 10001 10001 10001 01110", "V": "10001 10001 10001 10001 10001 01010 00100",
    "W": "10001 10001 10001 10101 10101 10101 01010", "X": "10001 10001 01010 00100 01010 10001 10001",
    "Y": "10001 10001 10001 01010 00100 00100 00100", "Z": "11111 00001 00010 00100 01000 10000 11111",
    "0": "01110 10001 10011 10101 11001 10001 01110", "1": "00100 01100 00100 00100 00100 00100 01110",
    "2": "01110 10001 00001 00010 00100 01000 11111", "3": "11111 00010 00100 00010 00001 10001 01110",
    "4": "00010 00110 01010 10010 11111 00010 00010", "5": "11111 10000 11110 00001 00001 10001 01110",
    "6": "00110 01000 10000 11110 10001 10001 01110", "7": "11111 00001 00010 00100 01000 01000 01000",
    "8": "01110 10001 10001 01110 10001 10001 01110", "9": "01110 10001 10001 01111 00001 00010 01100",
    " ": "00000 00000 00000 00000 00000 00000 00000", ".": "00000 00000 00000 00000 00000 01100 01100",
    ",": "00000 00000 00000 00000 01100 00100 01000", ":": "00000 01100 01100 00000 01100 01100 00000",
    "-": "00000 00000 00000 11111 00000 00000 00000", "_": "00000 00000 00000 00000 00000 00000 11111",
    "=": "00000 00000 11111 00000 11111 00000 00000", "(": "00010 00100 01000 01000 01000 00100 00010",
    ")": "01000 00100 00010 00010 00010 00100 01000", "/": "00000 00001 00010 00100 01000 10000 00000",
    "%": "11000 11001 00010 00100 01000 10011 00011", "+": "00000 00100 00100 11111 00100 00100 00000",
    "*": "00000 00100 10101 01110 10101 00100 00000", "?": "01110 10001 00001 00010 00100 00000 00100",
}
_FONT = {c: np.array([[b == "1" for b in row] for row in rows.split()], bool)
         for c, rows in _FONT_ROWS.items()}
_ADVANCE = 6  # glyph width 5 plus one column of spacing
_LINE = 9     # glyph height 7 plus two rows of spacing


def text_image(text: str, scale: int = 1) -> np.ndarray:
    """(7*scale, 6*len*scale) boolean mask of ``text`` (unknown characters draw as '?')."""
    glyphs = [_FONT.get(c, _FONT["?"]) for c in text.upper()]
    spaced = [np.pad(g, ((0, 0), (0, 1))) for g in glyphs] or [np.zeros((7, 0), bool)]
    mask = np.concatenate(spaced, axis=1)
    return mask.repeat(scale, 0).repeat(scale, 1)


def compose(tiles, *, columns: int = 6, min_width: int = 192, gap: int = 4) -> np.ndarray:
    """Grid of labelled tiles.

    Args:
      tiles: sequence of (label, image) with label a str or a list of lines and image an
        (H, W, 3) uint8 array; all images share one shape.
      columns: tiles per row at most.
      min_width: small tiles are enlarged by the smallest integer factor reaching this width.
      gap: pixels of dark background between tiles.

    Returns:
      (rows*(H'+label), cols*W' + gaps, 3) uint8 image, white text on dark grey.
    """
    tiles = list(tiles)
    if not tiles:
        raise ValueError("compose needs at least one tile")
    shapes = {np.shape(img) for _, img in tiles}
    if len(shapes) != 1 or len(next(iter(shapes))) != 3:
        raise ValueError(f"tiles must share one (H, W, 3) shape, got {sorted(shapes)}")
    h, w, _ = next(iter(shapes))
    up = max(1, -(-min_width // w))
    th, tw = h * up, w * up
    lines = [[label] if isinstance(label, str) else list(label) for label, _ in tiles]
    text_scale = 2 if tw >= 2 * _ADVANCE * 16 else 1
    label_h = (max(len(ls) for ls in lines) * _LINE + 2) * text_scale
    cols = min(columns, len(tiles))
    rows = -(-len(tiles) // cols)
    out = np.full((rows * (th + label_h + gap) + gap, cols * (tw + gap) + gap, 3), 32, np.uint8)
    max_chars = max(1, (tw - 2) // (_ADVANCE * text_scale))
    for i, ((_, img), ls) in enumerate(zip(tiles, lines)):
        y0 = gap + (i // cols) * (th + label_h + gap)
        x0 = gap + (i % cols) * (tw + gap)
        out[y0:y0 + th, x0:x0 + tw] = np.asarray(img, np.uint8).repeat(up, 0).repeat(up, 1)
        for j, line in enumerate(ls):
            mask = text_image(line[:max_chars], text_scale)
            ty = y0 + th + (2 + j * _LINE) * text_scale
            region = out[ty:ty + mask.shape[0], x0 + 2:x0 + 2 + mask.shape[1]]
            region[mask[:region.shape[0], :region.shape[1]]] = 255
    return out
