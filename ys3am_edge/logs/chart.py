"""A small chart drawn with OpenCV (the runtime has no matplotlib and should not need one for a
plot a crew looks at): axes with round-numbered ticks, lines, dots, a legend."""

from __future__ import annotations

import math

import cv2
import numpy as np

FONT = cv2.FONT_HERSHEY_SIMPLEX
# BGR, distinguishable and printable
PALETTE = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
           (194, 119, 227), (127, 127, 127)]


def nice_ticks(lo: float, hi: float, n: int = 6) -> list[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(n, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step) * step
    return [round(first + k * step, 10) for k in range(int((hi - first) / step + 1e-9) + 1)]


def _fmt(v: float) -> str:
    return f"{v:.0f}" if abs(v) >= 100 or float(v).is_integer() else f"{v:.3g}"


def _limits(values, pad: float = 0.05, zero: bool = False) -> tuple[float, float]:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], float)
    if a.size == 0:
        return 0.0, 1.0
    lo, hi = float(a.min()), float(a.max())
    if zero:
        lo = min(lo, 0.0)
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    span = hi - lo
    return (lo if zero and lo == 0.0 else lo - pad * span), hi + pad * span


class Chart:
    def __init__(self, width: int, height: int, title: str, xlabel: str, ylabel: str, xlim, ylim,
                 equal: bool = False):
        self.img = np.full((height, width, 3), 255, np.uint8)
        self.left, self.right, self.top, self.bottom = 78, 18, 36, 48
        self.title, self.xlabel, self.ylabel = title, xlabel, ylabel
        self.x0, self.x1 = xlim
        self.y0, self.y1 = ylim
        if equal:  # the same metres per pixel on both axes (a map)
            pw, ph = self._plot_size()
            sx, sy = (self.x1 - self.x0) / pw, (self.y1 - self.y0) / ph
            s = max(sx, sy)
            cx, cy = (self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2
            self.x0, self.x1 = cx - s * pw / 2, cx + s * pw / 2
            self.y0, self.y1 = cy - s * ph / 2, cy + s * ph / 2
        self.legend_items: list[tuple[str, tuple, str]] = []
        self._axes()

    def _plot_size(self) -> tuple[int, int]:
        h, w = self.img.shape[:2]
        return w - self.left - self.right, h - self.top - self.bottom

    def px(self, x, y) -> np.ndarray:
        pw, ph = self._plot_size()
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        u = self.left + (x - self.x0) / (self.x1 - self.x0) * pw
        v = self.top + ph - (y - self.y0) / (self.y1 - self.y0) * ph
        return np.stack([u, v], axis=-1)

    def _text(self, s: str, org, scale=0.42, color=(30, 30, 30), thick=1, anchor="left") -> None:
        (tw, th), _ = cv2.getTextSize(s, FONT, scale, thick)
        x, y = int(org[0]), int(org[1])
        if anchor == "center":
            x -= tw // 2
        elif anchor == "right":
            x -= tw
        cv2.putText(self.img, s, (x, y), FONT, scale, color, thick, cv2.LINE_AA)

    def _axes(self) -> None:
        pw, ph = self._plot_size()
        grid = (225, 225, 225)
        for xv in nice_ticks(self.x0, self.x1):
            u = int(round(self.px(xv, self.y0)[0]))
            cv2.line(self.img, (u, self.top), (u, self.top + ph), grid, 1)
            self._text(_fmt(xv), (u, self.top + ph + 16), anchor="center")
        for yv in nice_ticks(self.y0, self.y1):
            v = int(round(self.px(self.x0, yv)[1]))
            cv2.line(self.img, (self.left, v), (self.left + pw, v), grid, 1)
            self._text(_fmt(yv), (self.left - 6, v + 4), anchor="right")
        cv2.rectangle(self.img, (self.left, self.top), (self.left + pw, self.top + ph), (60, 60, 60), 1)
        self._text(self.title, (self.left, 22), scale=0.55, thick=1, color=(0, 0, 0))
        self._text(self.xlabel, (self.left + pw // 2, self.top + ph + 38), anchor="center")
        # the y label, written sideways
        (tw, th), _ = cv2.getTextSize(self.ylabel, FONT, 0.42, 1)
        strip = np.full((th + 8, tw + 4, 3), 255, np.uint8)
        cv2.putText(strip, self.ylabel, (2, th + 2), FONT, 0.42, (30, 30, 30), 1, cv2.LINE_AA)
        strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
        y0 = max(self.top, self.top + ph // 2 - strip.shape[0] // 2)
        y1 = min(y0 + strip.shape[0], self.img.shape[0])
        self.img[y0:y1, 4:4 + strip.shape[1]] = strip[: y1 - y0]

    def line(self, xs, ys, label: str | None = None, color=None, thickness: int = 2) -> None:
        color = color or PALETTE[len(self.legend_items) % len(PALETTE)]
        pts = [(x, y) for x, y in zip(xs, ys) if y is not None and math.isfinite(y)]
        if len(pts) >= 2:
            p = np.round(self.px([a for a, _ in pts], [b for _, b in pts]) * 4).astype(np.int32)
            cv2.polylines(self.img, [p], False, color, thickness, cv2.LINE_AA, shift=2)
        elif pts:
            self.dots([pts[0][0]], [pts[0][1]], color=color, radius=3)
        if label:
            self.legend_items.append((label, color, "line"))

    def dots(self, xs, ys, label: str | None = None, color=None, radius: int = 2, filled: bool = True) -> None:
        color = color or PALETTE[len(self.legend_items) % len(PALETTE)]
        if len(xs):
            for u, v in np.round(self.px(xs, ys)).astype(int):
                cv2.circle(self.img, (int(u), int(v)), radius, color, -1 if filled else 2, cv2.LINE_AA)
        if label:
            self.legend_items.append((label, color, "dot" if filled else "ring"))

    def hline(self, y: float, color=(120, 120, 120)) -> None:
        v = int(round(self.px(self.x0, y)[1]))
        pw, _ = self._plot_size()
        cv2.line(self.img, (self.left, v), (self.left + pw, v), color, 1, cv2.LINE_AA)

    def note(self, s: str) -> None:
        self._text(s, (self.left + 6, self.top + 16), scale=0.4, color=(90, 90, 90))

    def legend(self) -> None:
        if not self.legend_items:
            return
        pw, _ = self._plot_size()
        w = max(cv2.getTextSize(t, FONT, 0.42, 1)[0][0] for t, _, _ in self.legend_items) + 40
        x, y = self.left + pw - w - 6, self.top + 8
        cv2.rectangle(self.img, (x, y), (x + w, y + 18 * len(self.legend_items) + 6), (255, 255, 255), -1)
        cv2.rectangle(self.img, (x, y), (x + w, y + 18 * len(self.legend_items) + 6), (180, 180, 180), 1)
        for k, (label, color, kind) in enumerate(self.legend_items):
            cy = y + 14 + 18 * k
            if kind == "line":
                cv2.line(self.img, (x + 6, cy - 4), (x + 26, cy - 4), color, 2, cv2.LINE_AA)
            else:
                cv2.circle(self.img, (x + 16, cy - 4), 4 if kind == "dot" else 6, color, -1 if kind == "dot" else 2,
                           cv2.LINE_AA)
            self._text(label, (x + 32, cy))


def stack(images: list[np.ndarray]) -> np.ndarray:
    w = max(i.shape[1] for i in images)
    return np.vstack([np.pad(i, ((0, 0), (0, w - i.shape[1]), (0, 0)), constant_values=255) for i in images])


def limits(values, pad: float = 0.05, zero: bool = False) -> tuple[float, float]:
    return _limits(values, pad, zero)
