"""One image of a dataset drawn with its grasps, with Pillow: its depth as gray height above
the table, and its grasps as rectangles in their label's colour (the plots' colours too).
"""

from __future__ import annotations

import numpy as np

from gmd.schema.conventions import grasp_corners
from gmd.schema.reader import ImageRecord

POSITIVE = (40, 200, 60)
NEGATIVE = (220, 40, 40)
# A scene's objects, tinted by their instance mask in turn: hues away from the grasps' green
# and red.
INSTANCE_TINTS = ((70, 130, 230), (230, 190, 40), (160, 90, 220), (40, 200, 210), (240, 130, 200))


def depth_to_gray(depth: np.ndarray) -> np.ndarray:
    """(h, w) uint8 of height above the table: the table dark, the object bright.

    The table is the plane fitted to the image border's depth (the object is in the middle),
    so a tilted camera's depth gradient does not drown the object.
    """
    valid = depth > 0
    if not valid.any():
        return np.zeros(depth.shape, np.uint8)
    rows, cols = np.indices(depth.shape)
    border = valid & (
        (rows < 10) | (cols < 10) | (rows >= depth.shape[0] - 10) | (cols >= depth.shape[1] - 10)
    )
    if border.sum() >= 3:
        design = np.column_stack([cols[border], rows[border], np.ones(border.sum())])
        plane, *_ = np.linalg.lstsq(design, depth[border], rcond=None)
        table = plane[0] * cols + plane[1] * rows + plane[2]
    else:
        table = np.full(depth.shape, depth[valid].max())
    height = np.where(valid, table - depth, 0.0)
    top = max(float(np.percentile(height[valid], 99.9)), 1e-3)
    gray = (np.clip(height / top, 0, 1) * 205 + 50).astype(np.uint8)
    gray[~valid] = 0
    return gray


def draw_record(record: ImageRecord, max_grasps: int = 25, seed: int = 0):
    """A PIL image of ``record`` with up to ``max_grasps`` grasps of each label drawn; in a
    scene each object is tinted by its instance mask."""
    from PIL import Image, ImageDraw

    gray = depth_to_gray(record.depth)
    pixels = np.repeat(gray[..., None], 3, axis=2)
    if record.instance is not None:
        tints = np.array(INSTANCE_TINTS, np.float64)
        shown = record.instance > 0
        tint = tints[(record.instance[shown].astype(int) - 1) % len(tints)]
        # Half the tint, half the height's gray: the shape stays readable under the colour.
        pixels[shown] = (0.5 * tint + 0.5 * pixels[shown]).astype(np.uint8)
    image = Image.fromarray(pixels, "RGB")
    draw = ImageDraw.Draw(image)
    table = record.grasps
    labels = table.column("label").to_numpy()
    rng = np.random.default_rng(seed)
    # Negatives first, so positives stay visible on top.
    for label, color in ((0, NEGATIVE), (1, POSITIVE)):
        rows = np.flatnonzero(labels == label)
        if len(rows) > max_grasps:
            rows = np.sort(rng.choice(rows, max_grasps, replace=False))
        if not len(rows):
            continue
        cols = {
            k: table.column(k).to_numpy()[rows] for k in ("u", "v", "angle", "width_px", "jaw_px")
        }
        corners = grasp_corners(
            cols["u"], cols["v"], cols["angle"], cols["width_px"], cols["jaw_px"]
        )
        for rectangle in corners:
            points = [tuple(p) for p in rectangle]
            draw.line([*points, points[0]], fill=color, width=2)
    return image
