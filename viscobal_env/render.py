"""Headless RGB renderer of the planar biped on its visco-elastic feet, drawn with matplotlib's Agg canvas.

The renderer keeps one matplotlib ``Figure`` (never pyplot's global state) and updates the data of
its artists on every frame; the ground and the fixed texts are drawn once into a cached background
(redrawn when the view moves or the label changes) and the rest is blitted over it, about 13 ms a
480 x 480 frame. A frame shows, in world coordinates (lateral y to the right, vertical
z up, metres, equal aspect):

* the ground line at z = 0 with a tick every 0.1 m (labelled every 0.5 m), the ground below it shaded;
* the base as a rectangle standing on the segment between the hips (its tilt is the base's);
* the legs as thick lines hip -> knee -> ankle, right leg red, left leg blue;
* each foot's contact spring as a zig-zag. In contact it runs from a fixed anchor
  ``SPRING_LENGTH`` below the spring's rest point ``(rest y, rest z - SPRING_LENGTH)`` up to the
  ankle, so a compression ``rest z - ankle z`` shortens it by as much and a tangential deflection
  tilts it. Out of contact it is drawn grey at its rest length under the ankle. A short dashed
  segment marks each spring's rest height. A spring compressed beyond its drawn length is
  drawn at ``MIN_SPRING_LENGTH`` in a warning colour;
* the contact force of each foot in contact as one arrow from the ankle, ``FORCE_SCALE`` metres
  per newton (1 m per 1000 N, written in the image), at most ``MAX_ARROW_LENGTH`` long;
* the centre of mass as a marker with a dashed vertical line to the ground;
* text: the time, the optional label and the contact forces.

The world window is fixed (``y in [-0.5, 0.5]``, ``z in [-0.25, 0.75]`` for a square image,
widened along one axis for other aspect ratios) and is recentred horizontally on the CoM, in steps
of ``RECENTRE_STEP``, when the CoM comes within ``RECENTRE_MARGIN`` of its lateral edge. Frames are
deterministic: the same state gives the same image, whatever was drawn before.

Example::

    renderer = BipedRenderer(480, 480)
    image = renderer.frame(state)  # np.ndarray, shape (480, 480, 3), dtype uint8
    renderer.close()
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon, Rectangle

from viscobal_env.errors import ConfigError, DimensionError

#: Contact-force arrow scale [m/N]: 1 m of arrow per 1000 N.
FORCE_SCALE = 1.0e-3
#: Longest force arrow drawn [m]; longer forces are drawn at this length (their value is in the text).
MAX_ARROW_LENGTH = 0.6
#: Drawn rest length of a contact spring [m]: its anchor sits this far below the rest point.
SPRING_LENGTH = 0.2
#: Shortest drawn spring [m], used when the ankle is compressed beyond ``SPRING_LENGTH``.
MIN_SPRING_LENGTH = 0.01
#: Minimum world window (y_min, y_max, z_min, z_max) [m], kept fully in view at any image size.
WORLD_WINDOW = (-0.5, 0.5, -0.25, 0.75)
#: The window is recentred on the CoM when the CoM is closer than this to its lateral edge [m].
RECENTRE_MARGIN = 0.1
#: A recentred window's centre is the CoM's lateral position rounded to a multiple of this [m], so that
#: the view moves in steps (and its cached background is reused) rather than every frame.
RECENTRE_STEP = 0.25
#: Image side limits [px], inclusive.
MIN_SIZE = 16
MAX_SIZE = 4096

_DPI = 100.0
_REFERENCE_SIZE = 480.0  # [px] image size at which fonts and line widths have their nominal size
_BACKGROUND = "#ffffff"
_GROUND_FILL = "#e9dcc4"
_GROUND_LINE = "#5b4a33"
_RIGHT = "#d62728"
_LEFT = "#1f77b4"
_BASE_FILL = "#9a9a9a"
_SPRING = "#303030"
_SPRING_FREE = "#a8a8a8"
_SPRING_BOTTOMED = "#ff7f0e"
_FORCE = "#2ca02c"
_COM = "#000000"
_SPRING_HALF_WIDTH = 0.03  # [m] half width of the zig-zag
_SPRING_TURNS = 5  # number of zig-zag teeth
_BASE_HEIGHT = 0.12  # [m] height of the drawn base rectangle above the hip line
_REST_MARK_HALF = 0.05  # [m] half width of the rest-height mark


@dataclass(frozen=True, eq=False)
class FrameState:
    """What one frame shows; arrays are copied to read-only float (bool) arrays and checked.

    ``eq=False``: two states compare (and hash) by identity, as numpy arrays have no scalar equality.

    Attributes:
        body_points: world (y, z) points [m], shape (7, 2), in the order base origin, right hip,
            right knee, right ankle, left hip, left knee, left ankle.
        rest_positions: contact springs' rest points (L y, L z, R y, R z) [m], shape (4,).
        forces: contact forces on the feet (L y, L z, R y, R z) [N], shape (4,).
        in_contact: whether each foot is in contact (left, right), shape (2,) bool.
        com: centre of mass (y, z) [m], shape (2,).
        time: simulation time [s].
        label: free text shown under the time, e.g. the stiffness and controller.

    Raises:
        DimensionError: (a ValueError) an array has the wrong shape.
        ValueError: a value is not finite, or ``label`` is not a string.
    """

    body_points: np.ndarray
    rest_positions: np.ndarray
    forces: np.ndarray
    in_contact: np.ndarray
    com: np.ndarray
    time: float
    label: str = ""

    def __post_init__(self) -> None:
        for name, shape, unit in (
            ("body_points", (7, 2), "m"),
            ("rest_positions", (4,), "m"),
            ("forces", (4,), "N"),
            ("com", (2,), "m"),
        ):
            object.__setattr__(self, name, _finite_array(name, getattr(self, name), shape, unit))
        contact = np.array(self.in_contact, dtype=bool)
        if contact.shape != (2,):
            raise DimensionError(f"in_contact must have shape (2,) (left, right), got shape {contact.shape}")
        contact.setflags(write=False)
        object.__setattr__(self, "in_contact", contact)
        try:
            time = float(self.time)
        except (TypeError, ValueError):
            raise ValueError(f"time must be a finite number [s], got {self.time!r}") from None
        if not math.isfinite(time):
            raise ValueError(f"time must be a finite number [s], got {self.time!r}")
        object.__setattr__(self, "time", time)
        if not isinstance(self.label, str):
            raise ValueError(f"label must be a str, got {type(self.label).__name__}")


def _finite_array(name: str, value, shape: tuple[int, ...], unit: str) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.shape != shape:
        raise DimensionError(f"{name} must have shape {shape} [{unit}], got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite [{unit}], got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _check_size(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not MIN_SIZE <= value <= MAX_SIZE:
        raise ConfigError(f"{name} must be an integer in [{MIN_SIZE}, {MAX_SIZE}] px, got {value!r}")
    return int(value)


def spring_polyline(
    bottom: np.ndarray, top: np.ndarray, half_width: float = _SPRING_HALF_WIDTH, turns: int = _SPRING_TURNS
) -> np.ndarray:
    """Zig-zag spring from ``bottom`` to ``top``: straight leads at both ends, ``turns`` teeth between.

    Args:
        bottom: (y, z) of the spring's lower end [m].
        top: (y, z) of the spring's upper end [m].
        half_width: half width of the zig-zag across the spring's axis [m].
        turns: number of teeth.

    Returns:
        The polyline's vertices [m], shape (2 * turns + 3, 2).
    """
    bottom = np.asarray(bottom, dtype=np.float64)
    top = np.asarray(top, dtype=np.float64)
    axis = top - bottom
    length = float(np.hypot(axis[0], axis[1]))
    if length > 0.0:
        unit = axis / length
    else:
        unit = np.array([0.0, 1.0])
    normal = np.array([-unit[1], unit[0]])
    lead = 0.12  # fraction of the length taken by each straight lead
    s = np.empty(2 * turns + 3)
    s[0], s[-1] = 0.0, 1.0
    s[1:-1] = np.linspace(lead, 1.0 - lead, 2 * turns + 1)
    side = np.zeros(2 * turns + 3)
    side[2:-2] = np.where(np.arange(2 * turns - 1) % 2 == 0, 1.0, -1.0)
    return bottom + np.outer(s * length, unit) + np.outer(side * half_width, normal)


def arrow_polygon(
    start: np.ndarray, vector: np.ndarray, width: float, head_width: float, head_length: float
) -> np.ndarray:
    """Outline of a straight arrow from ``start`` along ``vector``, with its head at ``start + vector``.

    Args:
        start: (y, z) of the arrow's tail [m].
        vector: (dy, dz) of the arrow [m]; a zero vector gives a degenerate (invisible) outline.
        width: shaft width [m].
        head_width: head width [m].
        head_length: head length [m]; shortened to the arrow's length for short arrows.

    Returns:
        The outline's vertices [m], shape (7, 2).
    """
    start = np.asarray(start, dtype=np.float64)
    vector = np.asarray(vector, dtype=np.float64)
    length = float(np.hypot(vector[0], vector[1]))
    if length == 0.0:
        return np.repeat(start[None, :], 7, axis=0)
    unit = vector / length
    normal = np.array([-unit[1], unit[0]])
    head = min(head_length, length)
    neck = start + (length - head) * unit
    tip = start + vector
    w, hw = 0.5 * width, 0.5 * head_width
    return np.array(
        [
            start + w * normal,
            neck + w * normal,
            neck + hw * normal,
            tip,
            neck - hw * normal,
            neck - w * normal,
            start - w * normal,
        ]
    )


class BipedRenderer:
    """Renders ``FrameState`` s to RGB images, reusing one matplotlib figure.

    Args:
        width: image width [px], an integer in [16, 4096].
        height: image height [px], an integer in [16, 4096].

    Raises:
        ConfigError: (a ValueError) ``width`` or ``height`` is not an integer in range; the message
            names the parameter, the range and the value.
    """

    def __init__(self, width: int = 480, height: int = 480) -> None:
        self.width = _check_size("width", width)
        self.height = _check_size("height", height)
        y0, y1, z0, z1 = WORLD_WINDOW
        scale = min(self.width / (y1 - y0), self.height / (z1 - z0))  # [px/m]
        self._half_span_y = 0.5 * self.width / scale
        half_z = 0.5 * self.height / scale
        mid_z = 0.5 * (z0 + z1)
        self._zlim = (mid_z - half_z, mid_z + half_z)
        k = min(self.width, self.height) / _REFERENCE_SIZE  # font and line-width factor
        self._closed = False

        self._figure = Figure(figsize=(self.width / _DPI, self.height / _DPI), dpi=_DPI, facecolor=_BACKGROUND)
        self._canvas = FigureCanvasAgg(self._figure)
        ax = self._figure.add_axes((0.0, 0.0, 1.0, 1.0))
        ax.set_axis_off()
        ax.set_facecolor(_BACKGROUND)
        ax.set_aspect("auto")  # the limits already have the image's aspect: 1 m is as long in y and z
        ax.set_ylim(*self._zlim)
        ax.set_xlim(-self._half_span_y, self._half_span_y)
        self._ax = ax

        # Ground: shading below z = 0, the surface line and 0.1 m ticks (updated with the window).
        self._ground = Rectangle(
            (0.0, self._zlim[0] - 1.0), 1.0, 1.0 - self._zlim[0], facecolor=_GROUND_FILL, edgecolor="none", zorder=0
        )
        ax.add_patch(self._ground)
        self._ground_line = Line2D([], [], color=_GROUND_LINE, linewidth=2.0 * k, zorder=1)
        self._ground_ticks = Line2D([], [], color=_GROUND_LINE, linewidth=1.0 * k, zorder=1)
        ax.add_line(self._ground_line)
        ax.add_line(self._ground_ticks)

        # Springs (left, right), rest-height marks, force arrows.
        self._springs = [
            Line2D([], [], color=_SPRING, linewidth=1.6 * k, solid_joinstyle="miter", zorder=3) for _ in range(2)
        ]
        self._anchors = [
            Line2D([], [], color=_SPRING, linewidth=3.0 * k, solid_capstyle="butt", zorder=3) for _ in range(2)
        ]
        self._rest_marks = [
            Line2D([], [], color=_GROUND_LINE, linewidth=1.0 * k, linestyle=(0, (3, 2)), zorder=2) for _ in range(2)
        ]
        self._arrows = [
            Polygon(np.zeros((7, 2)), closed=True, facecolor=_FORCE, edgecolor="none", alpha=0.9, zorder=7)
            for _ in range(2)
        ]
        for artist in (*self._springs, *self._anchors, *self._rest_marks):
            ax.add_line(artist)
        for arrow in self._arrows:
            ax.add_patch(arrow)

        # Body: base rectangle, hip segment, legs, joints.
        self._base = Polygon(
            np.zeros((4, 2)), closed=True, facecolor=_BASE_FILL, edgecolor="#404040", linewidth=1.0 * k, zorder=4
        )
        ax.add_patch(self._base)
        self._hips = Line2D([], [], color="#404040", linewidth=5.0 * k, solid_capstyle="round", zorder=5)
        leg_style = dict(
            linewidth=5.0 * k,
            solid_capstyle="round",
            solid_joinstyle="round",
            marker="o",
            markersize=5.0 * k,
            markerfacecolor="white",
            markeredgewidth=1.2 * k,
            zorder=6,
        )
        self._right_leg = Line2D([], [], color=_RIGHT, markeredgecolor=_RIGHT, **leg_style)
        self._left_leg = Line2D([], [], color=_LEFT, markeredgecolor=_LEFT, **leg_style)
        for line in (self._hips, self._right_leg, self._left_leg):
            ax.add_line(line)

        # CoM marker and its dashed projection to the ground.
        self._com_drop = Line2D([], [], color=_COM, linewidth=1.0 * k, linestyle=(0, (4, 3)), zorder=8)
        self._com = Line2D(
            [],
            [],
            color=_COM,
            marker="o",
            markersize=8.0 * k,
            markerfacecolor="#ffd700",
            markeredgewidth=1.5 * k,
            linestyle="none",
            zorder=9,
        )
        ax.add_line(self._com_drop)
        ax.add_line(self._com)

        # Text, in axes coordinates.
        font = 9.0 * k
        self._tick_font = 0.75 * font
        self._tick_labels: list = []
        # Time and forces change every frame; the label is drawn into the cached background.
        text_style = dict(transform=ax.transAxes, ha="left", va="top", fontsize=font, family="monospace", zorder=10)
        self._text = ax.text(0.02, 0.98, "", linespacing=1.3, **text_style)
        self._label = ax.text(0.02, 0.98, "", linespacing=1.3, **text_style)
        # Static texts: drawn into the cached background only.
        for z_axes, text, color in (
            (0.98, "force arrows: 1 m = 1000 N", _FORCE),
            (0.935, "right leg", _RIGHT),
            (0.895, "left leg", _LEFT),
        ):
            ax.text(
                0.98,
                z_axes,
                text,
                transform=ax.transAxes,
                ha="right",
                va="top",
                fontsize=0.9 * font,
                color=color,
                zorder=10,
            )

        # Blitting: everything that depends on the state is animated (left out of ``canvas.draw``) and
        # drawn over a cached background (ground and static texts), redrawn when the window moves.
        self._dynamic = sorted(
            (
                self._base,
                self._hips,
                self._right_leg,
                self._left_leg,
                self._com_drop,
                self._com,
                self._text,
                *self._springs,
                *self._anchors,
                *self._rest_marks,
                *self._arrows,
            ),
            key=lambda artist: artist.get_zorder(),
        )
        for artist in self._dynamic:
            artist.set_animated(True)
        self._background = None
        self._background_key: tuple[tuple[float, float], str] | None = None

    def window(self, com_y: float) -> tuple[float, float]:
        """Lateral world window (y_min, y_max) [m] for a CoM at lateral position ``com_y`` [m].

        Centred on y = 0 while the CoM is at least ``RECENTRE_MARGIN`` inside it, else centred on the CoM
        rounded to a multiple of ``RECENTRE_STEP`` (so the CoM is within ``RECENTRE_STEP / 2`` of the centre).
        The centre is clamped to +-1e6 m (only a diverged state goes that far).
        """
        half = self._half_span_y
        if abs(com_y) <= half - RECENTRE_MARGIN:
            centre = 0.0
        else:
            centre = float(RECENTRE_STEP * np.round(np.clip(com_y, -1e6, 1e6) / RECENTRE_STEP))
        return centre - half, centre + half

    def frame(self, state: FrameState) -> np.ndarray:
        """Draw ``state`` and return the image.

        Args:
            state: what to draw.

        Returns:
            The RGB image, shape (height, width, 3), dtype uint8 (a new array, not a view of the canvas).

        Raises:
            RuntimeError: the renderer was closed.
            TypeError: ``state`` is not a ``FrameState``.
        """
        if self._closed:
            raise RuntimeError("BipedRenderer.frame called after close()")
        if not isinstance(state, FrameState):
            raise TypeError(f"state must be a FrameState, got {type(state).__name__}")
        window = self.window(state.com[0])
        if (window, state.label) != self._background_key:
            self._update_ground(*window)
            self._label.set_text(f"\n{state.label}" if state.label else "")  # under the time line
            self._canvas.draw()  # draws the static artists only
            self._background = self._canvas.copy_from_bbox(self._figure.bbox)
            self._background_key = (window, state.label)
        self._update_body(state.body_points)
        self._update_contacts(state)
        com_y, com_z = state.com
        self._com.set_data([com_y], [com_z])
        self._com_drop.set_data([com_y, com_y], [com_z, 0.0])
        f = state.forces
        lines = [f"t = {state.time:.3f} s"]
        if state.label:
            lines.append("")  # the label's line, in the background
        lines.append(f"f_L = ({f[0]:.0f}, {f[1]:.0f}) N")
        lines.append(f"f_R = ({f[2]:.0f}, {f[3]:.0f}) N")
        self._text.set_text("\n".join(lines))
        self._canvas.restore_region(self._background)
        renderer = self._canvas.get_renderer()
        for artist in self._dynamic:
            if artist.get_visible():
                artist.draw(renderer)
        rgba = np.asarray(self._canvas.buffer_rgba())
        image = np.empty(rgba.shape[:2] + (3,), dtype=np.uint8)
        for channel in range(3):  # a per-channel copy is ~5x faster than copying the strided RGB view
            image[:, :, channel] = rgba[:, :, channel]
        if image.shape[:2] != (self.height, self.width):  # guard against a rounded canvas size
            image = _fit(image, self.height, self.width)
        return image

    def _update_ground(self, y_min: float, y_max: float) -> None:
        self._ax.set_xlim(y_min, y_max)
        self._ground.set_x(y_min - 0.1)
        self._ground.set_width(y_max - y_min + 0.2)
        self._ground_line.set_data([y_min - 0.1, y_max + 0.1], [0.0, 0.0])
        for label in self._tick_labels:
            label.remove()
        self._tick_labels = []
        if max(abs(y_min), abs(y_max)) > 1e5:  # a diverged state: no ticks
            self._ground_ticks.set_data([], [])
            return
        ticks = np.arange(math.ceil(y_min * 10.0), math.floor(y_max * 10.0) + 1)  # [0.1 m]
        major = ticks % 5 == 0  # every 0.5 m: a longer, labelled tick
        tick_len = np.where(major, 0.03, 0.015)
        ys = np.repeat(ticks / 10.0, 3)
        ys[2::3] = np.nan
        zs = np.column_stack([np.zeros(ticks.size), -tick_len, np.full(ticks.size, np.nan)]).ravel()
        self._ground_ticks.set_data(ys, zs)
        for tick in ticks[major]:
            self._tick_labels.append(
                self._ax.text(
                    tick / 10.0 + 0.008,
                    -0.012,
                    f"{tick / 10.0:g} m",
                    ha="left",
                    va="top",
                    fontsize=self._tick_font,
                    color=_GROUND_LINE,
                    zorder=1,
                )
            )

    def _update_body(self, points: np.ndarray) -> None:
        right_hip, left_hip = points[1], points[4]
        across = left_hip - right_hip
        length = float(np.hypot(across[0], across[1]))
        # The base's up axis: the hip line (right -> left, i.e. +y when upright) turned by +90 degrees.
        up = np.array([-across[1], across[0]]) / length if length > 0.0 else np.array([0.0, 1.0])
        self._base.set_xy(np.array([right_hip, left_hip, left_hip + _BASE_HEIGHT * up, right_hip + _BASE_HEIGHT * up]))
        self._hips.set_data([right_hip[0], left_hip[0]], [right_hip[1], left_hip[1]])
        self._right_leg.set_data(points[1:4, 0], points[1:4, 1])
        self._left_leg.set_data(points[4:7, 0], points[4:7, 1])

    def _update_contacts(self, state: FrameState) -> None:
        ankles = (state.body_points[6], state.body_points[3])  # left, right: the contact order
        for i, ankle in enumerate(ankles):
            rest_y, rest_z = state.rest_positions[2 * i], state.rest_positions[2 * i + 1]
            spring, anchor_line = self._springs[i], self._anchors[i]
            if state.in_contact[i]:
                anchor = np.array([rest_y, rest_z - SPRING_LENGTH])
                top = np.array(ankle, dtype=np.float64)
                bottomed = top[1] < anchor[1] + MIN_SPRING_LENGTH
                if bottomed:
                    top[1] = anchor[1] + MIN_SPRING_LENGTH
                spring.set_color(_SPRING_BOTTOMED if bottomed else _SPRING)
                mark_y = rest_y
                force = FORCE_SCALE * state.forces[2 * i : 2 * i + 2]
                norm = float(np.hypot(force[0], force[1]))
                if norm > MAX_ARROW_LENGTH:
                    force = force * (MAX_ARROW_LENGTH / norm)
                self._arrows[i].set_xy(arrow_polygon(ankle, force, width=0.012, head_width=0.035, head_length=0.04))
                self._arrows[i].set_visible(norm > 0.0)
            else:
                anchor = np.array([ankle[0], rest_z - SPRING_LENGTH])
                top = np.array([ankle[0], rest_z])
                spring.set_color(_SPRING_FREE)
                mark_y = ankle[0]
                self._arrows[i].set_visible(False)
            path = spring_polyline(anchor, top)
            spring.set_data(path[:, 0], path[:, 1])
            anchor_line.set_data([anchor[0] - 0.025, anchor[0] + 0.025], [anchor[1], anchor[1]])
            anchor_line.set_color(spring.get_color())
            self._rest_marks[i].set_data([mark_y - _REST_MARK_HALF, mark_y + _REST_MARK_HALF], [rest_z, rest_z])

    def close(self) -> None:
        """Release the figure; later ``frame`` calls raise ``RuntimeError``. Calling it twice is harmless."""
        if not self._closed:
            self._figure.clear()
            self._closed = True

    def __enter__(self) -> BipedRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fit(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Crop or edge-pad ``image`` to (height, width, 3)."""
    image = image[:height, :width]
    pad_h, pad_w = height - image.shape[0], width - image.shape[1]
    if pad_h or pad_w:
        image = np.pad(image, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return np.ascontiguousarray(image)
