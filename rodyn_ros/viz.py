"""Picture grids of 2.5D frames (RGB | depth colormap | mask), for previews, reconstructions and rollouts, and
line charts of figures (drawn with OpenCV: matplotlib is not a dependency)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def depth_to_color(depth: np.ndarray, d_min: float | None = None, d_max: float | None = None) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB (turbo colormap, near = red), NaN drawn black."""
    valid = np.isfinite(depth)
    if d_min is None or d_max is None:
        vals = depth[valid]
        d_min, d_max = (float(np.percentile(vals, 1)), float(np.percentile(vals, 99))) if vals.size else (0.0, 1.0)
    norm = np.clip((np.nan_to_num(depth, nan=d_max) - d_min) / max(d_max - d_min, 1e-6), 0, 1)
    bgr = cv2.applyColorMap(((1 - norm) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb[~valid] = 0
    return rgb


def no_mask_tile(h: int, w: int) -> np.ndarray:
    """A grey tile reading "no mask": a frame without a real mask must not look like an empty (black) mask."""
    tile = np.full((h, w, 3), 96, np.uint8)
    scale = w / 130.0
    (_, th), _ = cv2.getTextSize('mask', cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    for word, y in (('no', h // 2 - th // 3), ('mask', h // 2 + th + th // 3)):
        (tw, _), _ = cv2.getTextSize(word, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        cv2.putText(tile, word, ((w - tw) // 2, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (235, 235, 235), 1, cv2.LINE_AA)
    return tile


def frame_tile(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray | None,
               depth_range: tuple[float, float] | None = None) -> np.ndarray:
    """One frame as [RGB | depth | mask] side by side (mask None: a "no mask" tile)."""
    h, w = rgb.shape[:2]
    d = depth_to_color(depth, *(depth_range or (None, None)))
    m = no_mask_tile(h, w) if mask is None else np.repeat((mask > 0).astype(np.uint8)[..., None] * 255, 3, 2)
    return np.concatenate([rgb, d, m], axis=1)


def work_area_box(masks: np.ndarray, size: int) -> tuple[int, int, int, int]:
    """A size x size box (y0, x0, y1, x1) around the robot's tool: the robot-mask pixel farthest from where the
    mask meets the image border (the arm's base enters from there), over a stack of (N, H, W) masks.

    This is where the manipulated objects are, so a crop of it shows them at a readable size; with no robot
    pixels it is the image centre."""
    m = np.asarray(masks) > 0.5
    h, w = m.shape[-2:]
    size = min(size, h, w)
    ys, xs = np.nonzero(m.reshape(-1, h, w).any(0))
    if ys.size == 0:
        cy, cx = h // 2, w // 2
    else:
        border = (ys == 0) | (xs == 0) | (ys == h - 1) | (xs == w - 1)
        ey, ex = (ys[border].mean(), xs[border].mean()) if border.any() else (0.0, 0.0)
        far = int(np.argmax((ys - ey) ** 2 + (xs - ex) ** 2))
        cy, cx = int(ys[far]), int(xs[far])
    y0 = int(np.clip(cy - size // 2, 0, h - size))
    x0 = int(np.clip(cx - size // 2, 0, w - size))
    return y0, x0, y0 + size, x0 + size


def crop_upscaled(rgb: np.ndarray, box: tuple[int, int, int, int], out: int) -> np.ndarray:
    """The box of an (H, W, 3) image, resized to out x out (nearest: no invented detail)."""
    y0, x0, y1, x1 = box
    return cv2.resize(np.ascontiguousarray(rgb[y0:y1, x0:x1]), (out, out), interpolation=cv2.INTER_NEAREST)


def grid(rows: list[np.ndarray], pad: int = 2) -> np.ndarray:
    """Stack equally wide row images vertically with a white separator."""
    width = max(r.shape[1] for r in rows)
    out = []
    for r in rows:
        if r.shape[1] < width:
            r = np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255)
        out.extend([r, np.full((pad, width, 3), 255, np.uint8)])
    return np.concatenate(out[:-1], axis=0)


def save_png(path: str | Path, rgb: np.ndarray, scale: int = 1) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if scale > 1:
        rgb = cv2.resize(rgb, (rgb.shape[1] * scale, rgb.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f'could not write {path}')
    return path


LINE_COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]


def line_chart(series: dict[str, list[tuple[float, float]]], title: str = '', xlabel: str = '',
               y_range: tuple[float, float] | None = None, size: tuple[int, int] = (640, 400)) -> np.ndarray:
    """(H, W, 3) uint8 RGB: one line per named series of (x, y) points, axes with ticks, a legend. y_range
    None: the data's range with a margin. NaN points are left out."""
    w, h = size
    left, right, top, bottom = 60, 20, 40, 50
    img = np.full((h, w, 3), 255, np.uint8)
    pts_all = [(x, y) for pts in series.values() for x, y in pts if np.isfinite(y)]
    xmin = min([x for x, _ in pts_all] + [0.0])
    xmax = max([x for x, _ in pts_all] + [xmin + 1.0])
    if y_range is None:
        ys = [y for _, y in pts_all] or [0.0, 1.0]
        pad = max(1e-6, 0.08 * (max(ys) - min(ys)))
        y_range = (min(ys) - pad, max(ys) + pad)
    y0, y1 = y_range

    def px(x: float, y: float) -> tuple[int, int]:
        fx = (x - xmin) / max(xmax - xmin, 1e-9)
        fy = (y - y0) / max(y1 - y0, 1e-9)
        return int(left + (w - left - right) * fx), int(h - bottom - (h - top - bottom) * fy)

    font, grey = cv2.FONT_HERSHEY_SIMPLEX, (60, 60, 60)
    for k in range(6):
        y = y0 + (y1 - y0) * k / 5
        cv2.line(img, px(xmin, y), px(xmax, y), (225, 225, 225), 1)
        cv2.putText(img, f'{y:.3g}', (4, px(xmin, y)[1] + 4), font, 0.4, grey, 1)
    for k in range(5):
        x = xmin + (xmax - xmin) * k / 4
        cv2.putText(img, f'{x:.4g}', (px(x, y0)[0] - 10, h - bottom + 18), font, 0.4, grey, 1)
    cv2.rectangle(img, px(xmin, y1), px(xmax, y0), (0, 0, 0), 1)
    cv2.putText(img, xlabel, (w // 2 - 40, h - 12), font, 0.45, (0, 0, 0), 1)
    cv2.putText(img, title, (left, 25), font, 0.5, (0, 0, 0), 1)
    for i, (name, pts) in enumerate(series.items()):
        c = LINE_COLORS[i % len(LINE_COLORS)]
        xy = [px(x, y) for x, y in pts if np.isfinite(y)]
        for a, b in zip(xy, xy[1:]):
            cv2.line(img, a, b, c, 2, cv2.LINE_AA)
        for p in xy:
            cv2.circle(img, p, 3, c, -1)
        cv2.putText(img, name, (w - right - 170, top + 20 + 18 * i), font, 0.45, c, 1)
    return img


def bar_chart(groups: dict[str, dict[str, tuple[float, float, float]]], title: str = '',
              y_range: tuple[float, float] = (0.0, 1.0), size: tuple[int, int] = (640, 400)) -> np.ndarray:
    """(H, W, 3) uint8 RGB: per group (e.g. a task) one bar per series (value, low, high) with its interval as
    a whisker; a legend of the series. NaN values are left out."""
    w, h = size
    left, right, top, bottom = 50, 20, 40, 50
    img = np.full((h, w, 3), 255, np.uint8)
    y0, y1 = y_range
    font, grey = cv2.FONT_HERSHEY_SIMPLEX, (60, 60, 60)

    def py(y: float) -> int:
        return int(h - bottom - (h - top - bottom) * (min(max(y, y0), y1) - y0) / max(y1 - y0, 1e-9))

    for k in range(6):
        y = y0 + (y1 - y0) * k / 5
        cv2.line(img, (left, py(y)), (w - right, py(y)), (225, 225, 225), 1)
        cv2.putText(img, f'{y:.2g}', (4, py(y) + 4), font, 0.4, grey, 1)
    names = list(dict.fromkeys(n for g in groups.values() for n in g))
    slot = (w - left - right) / max(1, len(groups))
    bar = slot * 0.8 / max(1, len(names))
    for gi, (group, series) in enumerate(groups.items()):
        x_start = left + gi * slot + slot * 0.1
        for si, name in enumerate(names):
            if name not in series or not np.isfinite(series[name][0]):
                continue
            v, lo, hi = series[name]
            c = LINE_COLORS[si % len(LINE_COLORS)]
            x = int(x_start + si * bar)
            cv2.rectangle(img, (x, py(v)), (int(x + bar * 0.85), py(y0)), c, -1)
            xm = int(x + bar * 0.42)
            cv2.line(img, (xm, py(lo)), (xm, py(hi)), (0, 0, 0), 1)
            for yy in (lo, hi):
                cv2.line(img, (xm - 4, py(yy)), (xm + 4, py(yy)), (0, 0, 0), 1)
        cv2.putText(img, group, (int(x_start), h - bottom + 20), font, 0.45, (0, 0, 0), 1)
    cv2.rectangle(img, (left, py(y1)), (w - right, py(y0)), (0, 0, 0), 1)
    cv2.putText(img, title, (left, 25), font, 0.5, (0, 0, 0), 1)
    for i, name in enumerate(names):
        cv2.putText(img, name, (w - right - 150, top + 20 + 18 * i), font, 0.45, LINE_COLORS[i % len(LINE_COLORS)], 1)
    return img
