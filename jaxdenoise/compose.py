"""Side-by-side comparison images with text labels (labels drawn by Pillow).

``compose([(label_lines, rgb_u8), ...])`` lays 8-bit tiles out in a grid, enlarges small ones
by an integer factor (nearest neighbour, so pixels stay visible) and writes each tile's label
under it in Pillow's default font.
"""

from __future__ import annotations

import numpy as np

__all__ = ["compose", "label_font"]


def label_font(size: int):
    """Pillow's default font at ``size`` pixels (its bitmap font where FreeType is absent)."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one size only
        return ImageFont.load_default()


def _fit(text: str, font, width: int) -> str:
    """``text`` cut to the longest prefix that fits ``width`` pixels."""
    while text and font.getlength(text) > width:
        text = text[:-1]
    return text


def compose(tiles, *, columns: int = 6, min_width: int = 192, gap: int = 4) -> np.ndarray:
    """Grid of labelled tiles.

    Args:
      tiles: sequence of (label, image) with label a str or a list of lines and image an
        (H, W, 3) uint8 array; all images share one shape.
      columns: tiles per row at most.
      min_width: small tiles are enlarged by the smallest integer factor reaching this width.
      gap: pixels of dark background between tiles.

    Returns:
      (rows*(H'+label) + gaps, cols*W' + gaps, 3) uint8 image, white text on dark grey; a
      label line is 16 px tall under tiles at least 192 px wide, else 11 px (plus 4 px apart).
    """
    from PIL import Image, ImageDraw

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
    size = 16 if tw >= 192 else 11
    line_h = size + 4
    label_h = max(len(ls) for ls in lines) * line_h + 4
    cols = min(columns, len(tiles))
    rows = -(-len(tiles) // cols)
    out = np.full((rows * (th + label_h + gap) + gap, cols * (tw + gap) + gap, 3), 32, np.uint8)
    for i, (_, img) in enumerate(tiles):
        y0 = gap + (i // cols) * (th + label_h + gap)
        x0 = gap + (i % cols) * (tw + gap)
        out[y0:y0 + th, x0:x0 + tw] = np.asarray(img, np.uint8).repeat(up, 0).repeat(up, 1)
    canvas = Image.fromarray(out)
    draw, font = ImageDraw.Draw(canvas), label_font(size)
    for i, ls in enumerate(lines):
        y0 = gap + (i // cols) * (th + label_h + gap) + th + 2
        x0 = gap + (i % cols) * (tw + gap) + 2
        for j, line in enumerate(ls):
            draw.text((x0, y0 + j * line_h), _fit(str(line), font, tw - 4), fill=(255, 255, 255),
                      font=font)
    return np.asarray(canvas)
