"""PNG frames of the particles (and DEM disks), off-screen.

Primary path: Taichi GGUI with ``show_window=False`` (Vulkan; lavapipe renders it on a machine
without a GPU). Fallback: the legacy ``ti.GUI(show_gui=False)`` software canvas. When neither
starts, frames are disabled with one warning; rendering never stops a run.

Taichi must be initialised (any arch) before a :class:`FrameRenderer` is made.

Taichi 1.7's GGUI crashes (segfault) when two windows that have both drawn exist at once and one is
destroyed, or at exit. So there is one off-screen GGUI window per process, shared by every
renderer: it is re-created (the old one destroyed first) only when a renderer of another size
draws, and kept across ``ti.init`` (it survives a re-initialisation; the fields do not).
"""
from __future__ import annotations

import contextlib
import logging
from typing import Optional, Sequence

import numpy as np

from .output import atomic_path

log = logging.getLogger("taichi_mps")

FLUID, WALL, DUMMY, GHOST = 0, 1, 2, 3

BACKGROUND = (1.0, 1.0, 1.0)
WALL_COLOR = (0.60, 0.60, 0.60)
DUMMY_COLOR = (0.35, 0.35, 0.35)
FLUID_COLOR = (0.20, 0.45, 0.85)  # fluid when there is nothing to colour by (color_by 'type')
DISK_COLOR = (1.00, 0.55, 0.10)
DISK_EDGE_COLOR = (0.55, 0.27, 0.02)

# viridis, 9 evenly spaced samples (#440154 ... #fde725), interpolated linearly
_VIRIDIS = np.array([
    [0x44, 0x01, 0x54], [0x47, 0x2D, 0x7B], [0x3B, 0x52, 0x8B], [0x2C, 0x72, 0x8E], [0x21, 0x91, 0x8C],
    [0x28, 0xAE, 0x80], [0x5E, 0xC9, 0x62], [0xAD, 0xDC, 0x30], [0xFD, 0xE7, 0x25],
], dtype=np.float64) / 255.0

COLOR_BY = ("pressure", "velocity", "number_density", "type")
BACKENDS = ("ggui", "gui", "none")


def colormap(x: np.ndarray) -> np.ndarray:
    """Map values in [0, 1] (clipped; NaN -> 0) to viridis RGB in [0, 1], shape (n, 3) float32."""
    x = np.nan_to_num(np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0), nan=0.0)
    k = len(_VIRIDIS) - 1
    s = x * k
    i = np.minimum(s.astype(np.int64), k - 1)
    f = (s - i)[..., None]
    return ((1.0 - f) * _VIRIDIS[i] + f * _VIRIDIS[i + 1]).astype(np.float32)


_SHARED: dict = {"window": None, "size": None}


def _shared_window(size: tuple[int, int], name: str):
    """The process-wide GGUI window, (re-)made at ``size``. Never two windows at once."""
    import taichi as ti

    win = _SHARED["window"]
    if win is not None and _SHARED["size"] == size:
        return win
    release_ggui()
    with _quiet_taichi():
        win = ti.ui.Window(name, size, show_window=False, vsync=False)
    _SHARED["window"], _SHARED["size"] = win, size
    return win


def release_ggui() -> None:
    """Destroy the shared GGUI window (a later GGUI render makes a new one)."""
    win = _SHARED["window"]
    _SHARED["window"] = _SHARED["size"] = None
    if win is not None:
        with contextlib.suppress(Exception):
            win.destroy()


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    msg = text[0] if text else ""
    return f"{type(exc).__name__}: {msg}"[:200]


@contextlib.contextmanager
def _quiet_taichi():
    """Silence Taichi's own warnings (GGUI's staging kernels warn about f64 -> f32 under default_fp=f64)."""
    import taichi as ti

    levels = ("trace", "debug", "info", "warn", "error", "critical")
    current = next((lv for lv in levels if ti._logging.is_logging_effective(lv)), "warn")
    ti.set_logging_level("error")
    try:
        yield
    finally:
        ti.set_logging_level(current)


class FrameRenderer:
    """Draws one PNG per call to :meth:`render`.

    ``size`` is (width, height) in pixels; ``box`` = (xmin, xmax, ymin, ymax) is the world region
    shown, scaled uniformly and centred (letterboxed) so the aspect ratio is kept; y is up.
    ``color_by`` names what ``values`` holds (only used to decide whether the fluid is coloured by
    value: 'type' draws it in one colour). ``particle_spacing`` (l0) sets the drawn particle
    diameter; by default it is estimated once from the first frame. ``prefer`` is the first backend
    to try: 'ggui' (then 'gui'), 'gui' (GGUI not tried) or 'none' (frames off).
    """

    def __init__(self, size: Sequence[int] = (960, 640), box: Sequence[float] = (0.0, 1.0, 0.0, 1.0),
                 color_by: str = "pressure", *, particle_spacing: Optional[float] = None,
                 prefer: str = "ggui", name: str = "taichi-mps"):
        if color_by not in COLOR_BY:
            raise ValueError(f"color_by: {color_by!r} is not one of {COLOR_BY}")
        if prefer not in BACKENDS:
            raise ValueError(f"prefer: {prefer!r} is not one of {BACKENDS}")
        w, h = (int(v) for v in size)
        if w < 8 or h < 8:
            raise ValueError(f"size: {size} is too small")
        xmin, xmax, ymin, ymax = (float(v) for v in box)
        if not (xmax > xmin and ymax > ymin):
            raise ValueError(f"box: empty region {box}")
        self.size = (w, h)
        self.box = (xmin, xmax, ymin, ymax)
        self.color_by = color_by
        self.particle_spacing = particle_spacing
        self.name = name
        self.last_vrange: Optional[tuple[float, float]] = None
        # world -> pixel: x_px = ox + s (x - xmin), y_px = oy + s (y - ymin)
        self._scale = min(w / (xmax - xmin), h / (ymax - ymin))
        self._ox = 0.5 * (w - self._scale * (xmax - xmin))
        self._oy = 0.5 * (h - self._scale * (ymax - ymin))
        self._gui = None
        self._prog = None
        self._fields: dict = {}
        self.backend = "none"
        self._start(prefer)

    # ------------------------------------------------------------------------------------------
    # Backends
    # ------------------------------------------------------------------------------------------
    def _start(self, prefer: str) -> None:
        errors = []
        order = {"ggui": ("ggui", "gui"), "gui": ("gui",), "none": ()}[prefer]
        for backend in order:
            try:
                (self._start_ggui if backend == "ggui" else self._start_gui)()
                self.backend = backend
                break
            except Exception as exc:  # no Vulkan driver, no display library, ...
                errors.append((backend, _first_line(exc)))
        else:
            self.backend = "none"
        if errors and self.backend == "gui":
            log.warning("frames: GGUI is not available (%s); using the ti.GUI fallback", errors[0][1])
        elif errors:
            log.warning("frames: no renderer could start (%s); frames are disabled",
                        "; ".join(f"{'GGUI' if b == 'ggui' else 'ti.GUI'}: {m}" for b, m in errors))

    def _start_ggui(self) -> None:
        from taichi.lang import impl

        prog = impl.get_runtime().prog
        if prog is None:
            raise RuntimeError("Taichi is not initialised (call init_taichi() before FrameRenderer)")
        _shared_window(self.size, self.name)
        self._prog = prog
        self._fields = {}

    def _start_gui(self) -> None:
        import taichi as ti

        self._gui = ti.GUI(self.name, res=self.size, background_color=_rgb_hex(BACKGROUND),
                           show_gui=False, fast_gui=False)

    def _ggui_field(self, key: str, n: int, make):
        """A field of at least ``n`` entries, allocated once and re-allocated only when ``n`` grows."""
        f = self._fields.get(key)
        if f is None or f.shape[0] < n:
            f = make(max(n, 1))
            self._fields[key] = f
        return f

    def close(self) -> None:
        """Stop drawing; the shared GGUI window stays for other renderers (see :func:`release_ggui`)."""
        if self._gui is not None:
            with contextlib.suppress(Exception):
                self._gui.close()
        self._gui = None
        self._fields = {}
        self.backend = "none"

    def __enter__(self) -> "FrameRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------
    # Geometry and colours (numpy)
    # ------------------------------------------------------------------------------------------
    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """World (n, 2) -> pixel coordinates (origin bottom left, y up)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        xmin, _, ymin, _ = self.box
        return np.stack([self._ox + self._scale * (xy[:, 0] - xmin),
                         self._oy + self._scale * (xy[:, 1] - ymin)], axis=1)

    def _estimate_spacing(self, pos: np.ndarray) -> float:
        """Median nearest-neighbour distance of up to 256 sampled particles (done once)."""
        n = len(pos)
        if n < 2:
            return 0.01 * min(self.box[1] - self.box[0], self.box[3] - self.box[2])
        rng = np.random.default_rng(0)
        sample = pos[rng.choice(n, size=min(n, 256), replace=False)]
        best = np.full(len(sample), np.inf)
        for start in range(0, n, 8192):
            chunk = pos[start:start + 8192]
            d2 = ((sample[:, None, :] - chunk[None, :, :]) ** 2).sum(-1)
            d2[d2 <= 1e-24] = np.inf
            best = np.minimum(best, d2.min(axis=1))
        d = np.sqrt(best[np.isfinite(best)])
        return float(np.median(d)) if len(d) else 0.01 * (self.box[1] - self.box[0])

    def _colors(self, types: np.ndarray, values: Optional[np.ndarray],
                vrange: Optional[Sequence[float]]) -> np.ndarray:
        n = len(types)
        col = np.empty((n, 3), dtype=np.float32)
        col[types == WALL] = WALL_COLOR
        col[types == DUMMY] = DUMMY_COLOR
        fluid = types == FLUID
        self.last_vrange = None
        if values is None or self.color_by == "type":
            col[fluid] = FLUID_COLOR
            return col
        v = np.asarray(values, dtype=np.float64)
        if v.ndim == 2:  # a vector (velocity): colour by its magnitude
            v = np.linalg.norm(v, axis=1)
        v = v.reshape(-1)
        if len(v) != n:
            raise ValueError(f"values: expected {n} values (one per particle), got {len(v)}")
        vf = v[fluid]
        if vrange is None:
            finite = vf[np.isfinite(vf)]
            lo, hi = (float(finite.min()), float(finite.max())) if len(finite) else (0.0, 1.0)
        else:
            lo, hi = float(vrange[0]), float(vrange[1])
        if not hi > lo:
            hi = lo + (abs(lo) * 1e-6 or 1.0)
        self.last_vrange = (lo, hi)
        col[fluid] = colormap((vf - lo) / (hi - lo))
        return col

    def _prepare(self, positions, types, values, disks, vrange):
        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] < 2:
            raise ValueError(f"positions: expected shape (n, 2), got {pos.shape}")
        pos = pos[:, :2]
        types = np.asarray(types).reshape(-1)
        if len(types) != len(pos):
            raise ValueError(f"types: expected {len(pos)} values, got {len(types)}")
        col = self._colors(types, values, vrange)
        # draw order: dummies, walls, fluid (on top); ghosts and unknown types are skipped
        order = np.concatenate([np.flatnonzero(types == t) for t in (DUMMY, WALL, FLUID)])
        if self.particle_spacing is None:
            self.particle_spacing = self._estimate_spacing(pos[order]) if len(order) else None
        l0 = self.particle_spacing or 0.0
        radius_px = max(0.5 * l0 * self._scale, 1.0)
        dpx = np.zeros((0, 3))
        if disks is not None:
            d = np.asarray(disks, dtype=np.float64).reshape(-1, 3)
            dpx = np.concatenate([self.to_pixels(d[:, :2]), (d[:, 2:3] * self._scale)], axis=1)
        return self.to_pixels(pos[order]), col[order], radius_px, dpx, len(pos)

    # ------------------------------------------------------------------------------------------
    # Drawing
    # ------------------------------------------------------------------------------------------
    def render(self, path, positions, types, values=None, disks=None, vrange=None) -> bool:
        """Write a PNG of the particles to ``path`` (atomically); returns False when frames are off.

        positions (n, 2) world coordinates; types (n,) ints (0 fluid, 1 wall, 2 dummy, 3 ghost: not
        drawn); values (n,) (or (n, 2): magnitude) colour the fluid, over ``vrange`` = (lo, hi) or
        the fluid's own min..max; disks (m, 3) rows [x, y, r] drawn as filled circles.
        Bad input shapes raise ValueError; a rendering failure switches to the fallback (one warning).
        """
        if self.backend == "none":
            return False
        pts, col, radius_px, dpx, n_all = self._prepare(positions, types, values, disks, vrange)
        while self.backend != "none":
            try:
                with atomic_path(path, suffix=".png") as tmp:
                    if self.backend == "ggui":
                        self._render_ggui(str(tmp), pts, col, radius_px, dpx, n_all)
                    else:
                        self._render_gui(str(tmp), pts, col, radius_px, dpx)
                return True
            except Exception as exc:
                failed = self.backend
                self.close()
                if failed == "ggui":
                    try:
                        self._start_gui()
                        self.backend = "gui"
                        log.warning("frames: GGUI failed (%s); using the ti.GUI fallback", _first_line(exc))
                        continue
                    except Exception as exc2:
                        log.warning("frames: GGUI failed (%s), the ti.GUI fallback too (%s); frames are disabled",
                                    _first_line(exc), _first_line(exc2))
                else:
                    log.warning("frames: ti.GUI failed (%s); frames are disabled", _first_line(exc))
                self.backend = "none"
        return False

    def _render_ggui(self, path: str, pts, col, radius_px, dpx, n_all: int) -> None:
        import taichi as ti
        from taichi.lang import impl

        prog = impl.get_runtime().prog
        if prog is not self._prog:  # Taichi was re-initialised: the fields are gone
            if prog is None:
                raise RuntimeError("Taichi is not initialised")
            self._prog, self._fields = prog, {}
        window = _shared_window(self.size, self.name)
        w, h = self.size
        n = len(pts)
        with _quiet_taichi():
            canvas = window.get_canvas()
            canvas.set_background_color(BACKGROUND)
            if n:
                # sized by the whole particle count, so a changing number of ghosts never re-allocates
                pf = self._ggui_field("pos", n_all, lambda m: ti.Vector.field(2, ti.f32, m))
                cf = self._ggui_field("col", n_all, lambda m: ti.Vector.field(3, ti.f32, m))
                cap = pf.shape[0]
                p = np.full((cap, 2), -10.0, dtype=np.float32)  # unused slots lie off-screen
                p[:n, 0] = pts[:, 0] / w
                p[:n, 1] = pts[:, 1] / h
                c = np.zeros((cap, 3), dtype=np.float32)
                c[:n] = col
                pf.from_numpy(p)
                cf.from_numpy(c)
                canvas.circles(pf, radius=radius_px / h, per_vertex_color=cf)
            m = len(dpx)
            if m:
                edge = max(1.0, 0.08 * float(np.median(dpx[:, 2])))
                dp = self._ggui_field("disk_pos", 2 * m, lambda k: ti.Vector.field(2, ti.f32, k))
                dr = self._ggui_field("disk_r", 2 * m, lambda k: ti.field(ti.f32, k))
                dc = self._ggui_field("disk_col", 2 * m, lambda k: ti.Vector.field(3, ti.f32, k))
                cap = dp.shape[0]
                p = np.full((cap, 2), -10.0, dtype=np.float32)
                r = np.zeros(cap, dtype=np.float32)
                c = np.zeros((cap, 3), dtype=np.float32)
                # an outline (darker, slightly bigger) then the fill
                for k, (grow, color) in enumerate(((edge, DISK_EDGE_COLOR), (0.0, DISK_COLOR))):
                    sl = slice(k * m, (k + 1) * m)
                    p[sl, 0] = dpx[:, 0] / w
                    p[sl, 1] = dpx[:, 1] / h
                    r[sl] = (dpx[:, 2] + grow) / h
                    c[sl] = color
                dp.from_numpy(p)
                dr.from_numpy(r)
                dc.from_numpy(c)
                canvas.circles(dp, radius=0.0, per_vertex_color=dc, per_vertex_radius=dr)
            window.save_image(path)

    def _render_gui(self, path: str, pts, col, radius_px, dpx) -> None:
        gui = self._gui
        w, h = self.size
        if len(pts):
            norm = np.stack([pts[:, 0] / w, pts[:, 1] / h], axis=1)
            gui.circles(norm, radius=radius_px, color=_rgb_u32(col))
        if len(dpx):
            norm = np.stack([dpx[:, 0] / w, dpx[:, 1] / h], axis=1)
            edge = max(1.0, 0.08 * float(np.median(dpx[:, 2])))
            gui.circles(norm, radius=dpx[:, 2] + edge, color=_rgb_hex(DISK_EDGE_COLOR))
            gui.circles(norm, radius=dpx[:, 2], color=_rgb_hex(DISK_COLOR))
        gui.show(path)  # writes the file and clears the canvas


def _rgb_u32(col: np.ndarray) -> np.ndarray:
    c = np.clip(np.rint(np.asarray(col) * 255.0), 0, 255).astype(np.uint32)
    return (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]


def _rgb_hex(rgb: Sequence[float]) -> int:
    return int(_rgb_u32(np.array([rgb], dtype=np.float64))[0])


__all__ = ["FrameRenderer", "colormap", "release_ggui", "FLUID", "WALL", "DUMMY", "GHOST"]
