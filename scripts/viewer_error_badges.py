"""Find rerun's red error badges (the "!" a view shows for a visualizer error, e.g. "Can't
visualize 3D content that is under a pinhole projection") in viewer screenshots.

These errors are drawn by the viewer (egui, on a canvas) and never reach the browser console, so
scripts/check_viewer.sh looks for the badge's colour: a 20 x 20 px tile with many pixels of
rerun's error red. Prints one line per screenshot with badges; exits 1 if there are any.

usage: python scripts/viewer_error_badges.py SHOT.png [...]
"""

from __future__ import annotations

import sys

import numpy as np
from PIL import Image

ERROR_RGB = np.array([236, 0, 79])  # rerun 0.41's error red (light theme)
TILE = 20
MIN_PIXELS = 40  # the badge is a ~16 px disc with a white "!"; stray data pixels are not this dense


def badges(path: str) -> list[tuple[int, int]]:
    """(x, y) of every tile that holds a badge."""
    im = np.asarray(Image.open(path).convert("RGB")).astype(np.int16)
    close = np.all(np.abs(im - ERROR_RGB) <= 14, axis=2)
    h, w = close.shape
    found = []
    for y in range(0, h - TILE // 2, TILE // 2):  # half-overlapping tiles: a badge on a tile edge counts
        for x in range(0, w - TILE // 2, TILE // 2):
            if close[y : y + TILE, x : x + TILE].sum() >= MIN_PIXELS:
                found.append((x, y))
    return found


def main(paths: list[str]) -> int:
    bad = 0
    for path in paths:
        hits = badges(path)
        if hits:
            bad += 1
            print(f"{path}: rerun error badge near (x, y) = {hits[0]} ({len(hits)} tiles)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
