"""OpenCV's HOG people detector in NumPy, for OpenCV builds that no longer have it (OpenCV 5).

A port of ``cv2.HOGDescriptor()`` with its defaults (64 x 128 window, 16 x 16 blocks of 2 x 2
cells of 8 x 8 pixels, 9 unsigned orientation bins, gamma correction, Gaussian block weights
with sigma 4, L2-Hys at 0.2) scored by ``cv2.HOGDescriptor_getDefaultPeopleDetector()``
(Dalal and Triggs' pedestrian SVM) and searched as ``detectMultiScale(winStride=(8, 8),
padding=(8, 8), scale=1.05, hitThreshold=0, finalThreshold=2)`` does, grouping and clipping
to the image included. It follows OpenCV 4's modules/objdetect/src/hog.cpp step by step (the
channel with the largest gradient, OpenCV's polynomial atan, bilinear cell weights clipped to
the block, the block layout column by column). Checked against OpenCV 4.10 in a separate
environment: every window's score within 2e-6, and the same boxes on 26 drawn scenes of four
sizes (240 x 320 to 480 x 854, 0 to 3 detections, clipped ones included); tests/test_curate_filter.py
holds OpenCV 4.10's boxes for two of them.

The SVM's 3,780 weights and bias, ``assets/hog_people_svm.npy``, were copied from OpenCV 4.10's
``getDefaultPeopleDetector()`` (OpenCV, Apache-2.0).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

WIN_W, WIN_H, CELL, NBINS = 64, 128, 8, 9
BLOCKS_X, BLOCKS_Y = WIN_W // CELL - 1, WIN_H // CELL - 1  # 7 x 15 blocks a window, stride one cell
PAD = 8  # detectMultiScale's padding, already a multiple of the cache stride (8)
SCALE_STEP, MAX_LEVELS, GROUP_THRESHOLD, GROUP_EPS = 1.05, 64, 2, 0.2
SVM_PATH = Path(__file__).resolve().parent / "assets" / "hog_people_svm.npy"
_GAMMA = np.sqrt(np.arange(256, dtype=np.float32))
# OpenCV's fastAtan2 polynomial (degrees), the angle cartToPolar gives the HOG
_ATAN = [np.float32(c * 180 / np.pi) for c in (0.9997878412794807, -0.3258083974640975, 0.1555786518463281,
                                                -0.04432655554792128)]


def _reflect101(index: np.ndarray, size: int) -> np.ndarray:
    if size == 1:
        return np.zeros_like(index)
    period = 2 * size - 2
    index = np.abs(index) % period
    return np.where(index >= size, period - index, index)


def _fast_atan2_rad(dy: np.ndarray, dx: np.ndarray) -> np.ndarray:
    ax, ay = np.abs(dx), np.abs(dy)
    steep = ax < ay
    c = np.where(steep, ax, ay) / (np.where(steep, ay, ax) + np.float32(np.finfo(np.float64).eps))
    c2 = c * c
    a = (((_ATAN[3] * c2 + _ATAN[2]) * c2 + _ATAN[1]) * c2 + _ATAN[0]) * c
    a = np.where(steep, np.float32(90) - a, a)
    a = np.where(dx < 0, np.float32(180) - a, a)
    a = np.where(dy < 0, np.float32(360) - a, a)
    return (a * np.float32(np.pi / 180)).astype(np.float32)


def gradients(image_bgr: np.ndarray) -> np.ndarray:
    """(Hp, Wp, 9) float32 orientation-binned gradient magnitude of the image padded by PAD."""
    img = _GAMMA[image_bgr]  # (H, W, 3)
    h, w = img.shape[:2]
    ys = _reflect101(np.arange(-PAD - 1, h + PAD + 1), h)
    xs = _reflect101(np.arange(-PAD - 1, w + PAD + 1), w)
    p = img[ys][:, xs]
    dx = p[1:-1, 2:] - p[1:-1, :-2]
    dy = p[2:, 1:-1] - p[:-2, 1:-1]
    mag2 = dx * dx + dy * dy
    # OpenCV keeps channel 2 over 1 only when strictly larger, and 0 unless strictly smaller
    two = mag2[..., 2] > mag2[..., 1]
    gx, gy, best = (np.where(two, a[..., 2], a[..., 1]) for a in (dx, dy, mag2))
    keep = best > mag2[..., 0]
    gx, gy = np.where(keep, gx, dx[..., 0]), np.where(keep, gy, dy[..., 0])
    mag = np.sqrt(gx * gx + gy * gy)
    angle = _fast_atan2_rad(gy, gx) * np.float32(NBINS / np.pi) - np.float32(0.5)
    lower = np.floor(angle)
    frac = angle - lower
    bin0 = lower.astype(np.int64).ravel() % NBINS
    base = np.arange(bin0.size) * NBINS  # flat indices: each pixel's two bins differ, so no index repeats
    binned = np.zeros(bin0.size * NBINS, dtype=np.float32)
    binned[base + bin0] = (mag * (1 - frac)).ravel()
    binned[base + (bin0 + 1) % NBINS] = (mag * frac).ravel()
    return binned.reshape(*mag.shape, NBINS)


def _block_kernel() -> np.ndarray:
    """(4 quadrants, 4 cells, 64 pixels): each block pixel's weight into each cell, Gaussian included."""
    idx = np.arange(2 * CELL, dtype=np.float32)
    gauss = np.exp(-((idx[:, None] - CELL) ** 2 + (idx[None, :] - CELL) ** 2) / np.float32(2 * 4.0 ** 2))
    pos = (idx + 0.5) / CELL - 0.5
    lower = np.floor(pos)
    frac = pos - lower
    axis = np.zeros((2 * CELL, 2), dtype=np.float32)  # pixel -> weight into cell 0 / 1 of its axis
    for cell in (0, 1):
        axis[:, cell] = np.where(lower == cell, 1 - frac, 0) + np.where(lower + 1 == cell, frac, 0)
    # OpenCV's histogram order inside a block: (cell x * 2 + cell y) * 9 + bin
    full = np.einsum("ij,ia,jb->baij", gauss, axis, axis).reshape(4, 2 * CELL, 2 * CELL)
    quads = full.reshape(4, 2, CELL, 2, CELL).transpose(1, 3, 0, 2, 4)  # (qy, qx, cell, i, j)
    return quads.reshape(4, 4, CELL * CELL).astype(np.float32)


_KERNEL = _block_kernel()


def block_histograms(binned: np.ndarray) -> np.ndarray:
    """(By, Bx, 36) L2-Hys normalised block histograms on the 8-pixel grid."""
    hc, wc = binned.shape[0] // CELL, binned.shape[1] // CELL
    tiles = binned[: hc * CELL, : wc * CELL].reshape(hc, CELL, wc, CELL, NBINS)
    tiles = tiles.transpose(0, 2, 4, 1, 3).reshape(hc * wc * NBINS, CELL * CELL)
    per_quad = (tiles @ _KERNEL.reshape(16, CELL * CELL).T).reshape(hc, wc, NBINS, 4, 4).transpose(0, 1, 3, 4, 2)
    blocks = (per_quad[:-1, :-1, 0] + per_quad[:-1, 1:, 1] + per_quad[1:, :-1, 2] + per_quad[1:, 1:, 3])
    blocks = blocks.reshape(hc - 1, wc - 1, 4 * NBINS)
    size = np.float32(4 * NBINS)
    blocks = blocks / (np.sqrt(np.sum(blocks * blocks, axis=2, keepdims=True)) + size * np.float32(0.1))
    blocks = np.minimum(blocks, np.float32(0.2))
    return blocks / (np.sqrt(np.sum(blocks * blocks, axis=2, keepdims=True)) + np.float32(1e-3))


class HogPeople:
    """``detect(image_bgr) -> (rects (K, 4) x y w h int, weights (K,))``, as OpenCV 4's detectMultiScale."""

    def __init__(self, svm_path: Path = SVM_PATH):
        svm = np.load(svm_path).astype(np.float32)
        if svm.shape != (BLOCKS_X * BLOCKS_Y * 4 * NBINS + 1,):
            raise ValueError(f"{svm_path}: expected {BLOCKS_X * BLOCKS_Y * 4 * NBINS + 1} SVM coefficients")
        # descriptor order: blocks column by column (x outer, y inner), 36 values each
        self._weights = svm[:-1].reshape(BLOCKS_X, BLOCKS_Y, 4 * NBINS).transpose(1, 0, 2)
        self._bias = float(svm[-1])

    def window_scores(self, image_bgr: np.ndarray) -> np.ndarray:
        """(nwy, nwx) SVM score of every window, 8-pixel steps, top-left at (8 x - 8, 8 y - 8)."""
        blocks = block_histograms(gradients(image_bgr))
        nwy, nwx = blocks.shape[0] - BLOCKS_Y + 1, blocks.shape[1] - BLOCKS_X + 1
        if nwy < 1 or nwx < 1:
            return np.zeros((0, 0), dtype=np.float64)
        scores = np.full((nwy, nwx), self._bias, dtype=np.float64)
        for by in range(BLOCKS_Y):
            for bx in range(BLOCKS_X):
                scores += blocks[by:by + nwy, bx:bx + nwx] @ self._weights[by, bx]
        return scores

    def detect(self, image_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        h, w = image_bgr.shape[:2]
        scales, scale, levels = [], 1.0, MAX_LEVELS
        for level in range(MAX_LEVELS):  # OpenCV's pyramid: the first level under one window is dropped
            scales.append(scale)
            if round(w / scale) < WIN_W or round(h / scale) < WIN_H:
                levels = level
                break
            scale *= SCALE_STEP
        scales = scales[: max(levels, 1)]
        rects, weights = [], []
        for s in scales:
            size = (round(w / s), round(h / s))
            small = image_bgr if size == (w, h) else cv2.resize(image_bgr, size, interpolation=cv2.INTER_LINEAR_EXACT)
            scores = self.window_scores(small)
            for wy, wx in zip(*np.nonzero(scores >= 0)):
                x, y = int(wx) * CELL - PAD, int(wy) * CELL - PAD
                rects.append((round(x * s), round(y * s), round(WIN_W * s), round(WIN_H * s)))
                weights.append(float(scores[wy, wx]))
        grouped, grouped_weights = group_rectangles(rects, weights)
        return clip_rectangles(grouped, grouped_weights, w, h)


def clip_rectangles(rects: np.ndarray, weights: np.ndarray, width: int, height: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's clipObjects: each x y w h box cut to the image; boxes left empty are dropped."""
    x1, y1 = np.maximum(rects[:, 0], 0), np.maximum(rects[:, 1], 0)
    x2, y2 = np.minimum(rects[:, 0] + rects[:, 2], width), np.minimum(rects[:, 1] + rects[:, 3], height)
    keep = (x2 > x1) & (y2 > y1)
    return np.stack([x1, y1, x2 - x1, y2 - y1], axis=1)[keep], weights[keep]


def group_rectangles(rects: list[tuple[int, int, int, int]], weights: list[float]
                     ) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's HOGDescriptor::groupRectangles(threshold 2, eps 0.2): cluster, average, drop nested."""
    n = len(rects)
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            (x1, y1, w1, h1), (x2, y2, w2, h2) = rects[i], rects[j]
            delta = GROUP_EPS * (min(w1, w2) + min(h1, h2)) * 0.5
            if (abs(x1 - x2) <= delta and abs(y1 - y2) <= delta and abs(x1 + w1 - x2 - w2) <= delta
                    and abs(y1 + h1 - y2 - h2) <= delta):
                parent[root(i)] = root(j)
    clusters: dict[int, list[int]] = {}
    for i in range(n):
        clusters.setdefault(root(i), []).append(i)
    groups = []
    for members in clusters.values():
        mean = np.mean([rects[i] for i in members], axis=0)
        groups.append((tuple(int(np.rint(v)) for v in mean), len(members), max(weights[i] for i in members)))
    out_rects, out_weights = [], []
    for r1, n1, w1 in groups:
        if n1 <= GROUP_THRESHOLD:
            continue
        nested = False
        for r2, n2, _ in groups:
            if r2 is r1 or n2 <= GROUP_THRESHOLD:
                continue
            dx, dy = int(np.rint(r2[2] * GROUP_EPS)), int(np.rint(r2[3] * GROUP_EPS))
            if (r1[0] >= r2[0] - dx and r1[1] >= r2[1] - dy and r1[0] + r1[2] <= r2[0] + r2[2] + dx
                    and r1[1] + r1[3] <= r2[1] + r2[3] + dy and (n2 > max(3, n1) or n1 < 3)):
                nested = True
                break
        if not nested:
            out_rects.append(r1)
            out_weights.append(w1)
    return np.asarray(out_rects, dtype=np.int64).reshape(-1, 4), np.asarray(out_weights, dtype=np.float64)
