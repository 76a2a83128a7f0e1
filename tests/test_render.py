"""Tests of the headless renderer viscobal_env.render."""

import time

import numpy as np
import pytest

from viscobal_env.render import BipedRenderer, FrameState, arrow_polygon, spring_polyline

BODY = np.array(
    [[0, 0.45], [-0.095, 0.45], [-0.095, 0.18], [-0.095, -0.12], [0.095, 0.45], [0.095, 0.18], [0.095, -0.12]]
)


def make_state(**overrides) -> FrameState:
    fields = dict(
        body_points=BODY,
        rest_positions=np.array([0.095, 0.0, -0.095, 0.0]),
        forces=np.array([0.0, 231.0, 0.0, 231.0]),
        in_contact=np.array([True, True]),
        com=np.array([0.0, 0.41]),
        time=1.25,
        label="soft | test",
    )
    fields.update(overrides)
    return FrameState(**fields)


@pytest.fixture
def renderer():
    r = BipedRenderer(480, 480)
    yield r
    r.close()


def test_frame_shape_and_dtype(renderer):
    image = renderer.frame(make_state())
    assert image.shape == (480, 480, 3)
    assert image.dtype == np.uint8
    assert image.flags["C_CONTIGUOUS"] and image.flags["WRITEABLE"]


@pytest.mark.parametrize("size", [(333, 217), (640, 360), (16, 16), (200, 600)])
def test_frame_shape_other_sizes(size):
    width, height = size
    with BipedRenderer(width, height) as r:
        assert r.frame(make_state()).shape == (height, width, 3)


def test_frame_is_non_trivial(renderer):
    image = renderer.frame(make_state())
    colours = np.unique(image.reshape(-1, 3), axis=0)
    assert len(colours) >= 3
    background = np.all(image == 255, axis=2)
    assert 1.0 - background.mean() >= 0.02
    # the two legs' colours are both present (right red, left blue)
    red = (image[:, :, 0] > 180) & (image[:, :, 1] < 80) & (image[:, :, 2] < 80)
    blue = (image[:, :, 2] > 150) & (image[:, :, 0] < 80)
    assert red.sum() > 200 and blue.sum() > 200


def test_compressed_and_uncompressed_springs_differ(renderer):
    compressed_body = BODY.copy()
    compressed_body[:, 1] += 0.02  # ankles 0.1 m below the rest height
    compressed = make_state(body_points=compressed_body)
    uncompressed_body = BODY.copy()
    uncompressed_body[:, 1] += 0.12  # ankles at the rest height
    uncompressed = make_state(body_points=uncompressed_body, forces=np.zeros(4))
    a = renderer.frame(compressed)
    b = renderer.frame(uncompressed)
    assert not np.array_equal(a, b)
    # the springs' region (below the ground, around the feet) differs, not only the body
    rows = slice(int(480 * 0.64), 480)  # z < 0 for the window z in [-0.25, 0.75]
    assert not np.array_equal(a[rows], b[rows])


def test_spring_length_follows_compression():
    anchor = np.array([0.0, -0.2])
    long = spring_polyline(anchor, np.array([0.0, 0.0]))
    short = spring_polyline(anchor, np.array([0.0, -0.1]))
    assert np.allclose(long[0], anchor) and np.allclose(long[-1], [0.0, 0.0])
    assert np.allclose(short[-1], [0.0, -0.1])
    assert np.ptp(long[:, 1]) == pytest.approx(0.2)
    assert np.ptp(short[:, 1]) == pytest.approx(0.1)


def test_arrow_polygon_tip_and_zero():
    outline = arrow_polygon(np.array([1.0, 2.0]), np.array([0.0, 0.231]), 0.01, 0.03, 0.04)
    assert np.allclose(outline[3], [1.0, 2.231])
    assert np.allclose(arrow_polygon(np.zeros(2), np.zeros(2), 0.01, 0.03, 0.04), 0.0)


def test_deterministic(renderer):
    state = make_state()
    a = renderer.frame(state)
    b = renderer.frame(state)
    assert np.array_equal(a, b)
    # also after other frames (a moved window, another label) and in a fresh renderer
    renderer.frame(make_state(com=np.array([3.0, 0.4]), label="other"))
    c = renderer.frame(state)
    with BipedRenderer(480, 480) as fresh:
        d = fresh.frame(state)
    assert np.array_equal(a, c)
    assert np.array_equal(a, d)


def test_returned_image_is_not_a_view_of_the_canvas(renderer):
    a = renderer.frame(make_state())
    kept = a.copy()
    renderer.frame(make_state(time=9.0, forces=np.array([100.0, 500.0, -50.0, 10.0])))
    assert np.array_equal(a, kept)


@pytest.mark.parametrize(
    "name, kwargs",
    [
        ("width", dict(width=0)),
        ("width", dict(width=5)),
        ("width", dict(width=100000)),
        ("width", dict(width=480.0)),
        ("width", dict(width=True)),
        ("height", dict(height=-1)),
        ("height", dict(height=10**6)),
        ("height", dict(height="480")),
    ],
)
def test_bad_sizes_raise(name, kwargs):
    with pytest.raises(ValueError, match=name) as info:
        BipedRenderer(**kwargs)
    message = str(info.value)
    assert "16" in message and "4096" in message  # the expected range
    assert repr(next(iter(kwargs.values()))) in message  # the value


@pytest.mark.parametrize(
    "field, value",
    [
        ("body_points", np.zeros((6, 2))),
        ("rest_positions", np.zeros(3)),
        ("forces", np.zeros((2, 2))),
        ("in_contact", np.array([True])),
        ("com", np.zeros(3)),
    ],
)
def test_bad_shapes_raise(field, value):
    with pytest.raises(ValueError, match=field):
        make_state(**{field: value})


def test_non_finite_values_raise():
    with pytest.raises(ValueError, match="forces"):
        make_state(forces=np.array([0.0, np.nan, 0.0, 1.0]))
    with pytest.raises(ValueError, match="time"):
        make_state(time=float("inf"))


def test_state_arrays_are_read_only_copies():
    body = BODY.copy()
    state = make_state(body_points=body)
    body[0, 0] = 99.0
    assert state.body_points[0, 0] == 0.0
    with pytest.raises(ValueError):
        state.body_points[0, 0] = 1.0


def test_huge_forces_do_not_raise(renderer):
    for forces in ([1e7, 1e9, -1e12, 5.0], [1e300, -1e300, 1e300, 1e300], [-5e4, 0.0, 0.0, -1e5]):
        image = renderer.frame(make_state(forces=np.array(forces)))
        assert image.shape == (480, 480, 3)


@pytest.mark.parametrize("com", [(3.0, 0.4), (-0.45, 0.4), (0.0, 50.0), (0.0, -40.0), (1e9, -1e9), (1e200, 0.0)])
def test_com_far_outside_window_does_not_raise(renderer, com):
    shift = np.array([com[0], 0.0])
    state = make_state(
        body_points=BODY + shift,
        com=np.array(com),
        rest_positions=np.array([0.095 + com[0], 0.0, -0.095 + com[0], 0.0]),
    )
    assert renderer.frame(state).shape == (480, 480, 3)


def test_window_recentres_on_the_com(renderer):
    assert renderer.window(0.0) == (-0.5, 0.5)
    assert renderer.window(0.35) == (-0.5, 0.5)
    y_min, y_max = renderer.window(0.7)
    assert y_min < 0.7 < y_max and abs(0.5 * (y_min + y_max) - 0.7) <= 0.125
    # a recentred view shows the robot: its legs' colours are in the image
    state = make_state(body_points=BODY + [0.7, 0.0], com=np.array([0.7, 0.41]))
    image = renderer.frame(state)
    red = (image[:, :, 0] > 180) & (image[:, :, 1] < 80) & (image[:, :, 2] < 80)
    assert red.sum() > 200


def test_one_foot_in_the_air_and_tilted_base(renderer):
    body = BODY.copy()
    body[4:, 1] += 0.1
    angle = 0.3
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    body = (body - body[0]) @ rot.T + body[0]
    state = make_state(body_points=body, in_contact=np.array([False, True]), forces=np.array([0, 0, 40.0, 462.0]))
    assert renderer.frame(state).shape == (480, 480, 3)


def test_close_is_idempotent_and_frame_after_close_raises():
    r = BipedRenderer(64, 64)
    r.frame(make_state())
    r.close()
    r.close()
    with pytest.raises(RuntimeError):
        r.frame(make_state())


def test_frame_time(renderer):
    state = make_state()
    renderer.frame(state)
    times = []
    for i in range(20):
        s = make_state(time=0.001 * i)
        t0 = time.perf_counter()
        renderer.frame(s)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 0.1  # generous bound for loaded CI machines; typically ~13 ms
