"""select_views: hand-made C-arm sequences and hypothesis properties of the greedy newest-first rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fluorotwin.geometry.camera import angle_between
from fluorotwin.geometry.carm import CArmPose
from fluorotwin.views import View, select_views

# A tiny detector keeps camera construction cheap; the angles do not depend on the pixel count.
POSE = CArmPose(sid=530.0, sdd=1020.0, detector_size=(300.0, 300.0), pixels=(8, 8))


def view(alpha: float, beta: float = 0.0, timestamp: float | None = None, view_id=None, **pose) -> View:
    camera = POSE.replace(alpha=alpha, beta=beta, **pose).camera()
    return View(None, camera, timestamp=timestamp, view_id=view_id, metadata={"angles": (alpha, beta)})


def alphas(views: list[View]) -> list[float]:
    out = []
    for v in views:
        d = v.camera.principal_axis
        out.append(round(math.degrees(math.atan2(float(d[0]), -float(d[1]))), 6))
    return out


# ---------------------------------------------------------------------------------------- hand-made
def test_ap_then_lateral_keeps_both():
    ap, lateral = view(0, view_id="ap"), view(90, view_id="lat")
    assert select_views([ap], lateral) == [lateral, ap]


@pytest.mark.parametrize(
    ("alphas_deg", "timestamps", "kept"),
    [
        # Listing order does not matter when timestamps are given.
        pytest.param((0, 4, 90), (1.0, 2.0, 3.0), ("b", "b"), id="the-later-timestamp-in-any-order"),
        pytest.param((0, 5, 60), (None, None, None), ("b", "a"), id="no-timestamps-the-last-listed"),
        pytest.param((0, 3, 90), (1.0, 1.0, 2.0), ("b", "a"), id="equal-timestamps-the-last-listed"),
    ],
)
def test_of_two_near_duplicates_the_most_recent_is_kept(alphas_deg, timestamps, kept):
    a, b, current = (view(alpha, timestamp=t) for alpha, t in zip(alphas_deg, timestamps, strict=True))
    named = {"a": a, "b": b}
    assert select_views([a, b], current) == [current, named[kept[0]]]
    assert select_views([b, a], current) == [current, named[kept[1]]]


def test_exactly_min_separation_is_separated():
    # float64 rounding puts alpha 0 and 30 at 29.999999999999996°: the documented tolerance accepts it.
    ap, oblique = view(0), view(30)
    assert float(angle_between(ap.camera, oblique.camera)) <= 30.0
    assert select_views([ap], oblique) == [oblique, ap]
    assert len(select_views([view(0)], view(29.9))) == 1


def test_view_between_dedupe_and_min_separation_is_skipped_and_does_not_block_older():
    # current at 0°, a newer view X at 25° (skipped: < 30° from current), an older Y at 32° (7° from X).
    # X is skipped for good and, not being selected, does not shadow Y: Y is 32° from current.
    current = view(0, timestamp=10.0)
    x, y = view(25, timestamp=9.0, view_id="x"), view(32, timestamp=8.0, view_id="y")
    assert select_views([y, x], current) == [current, y]


def test_typical_alternating_sequence():
    # AP, lateral, AP again, 45° oblique, then a 20° oblique as the current image.
    history = [view(0, timestamp=0), view(90, timestamp=1), view(2, timestamp=2), view(45, timestamp=3)]
    current = view(20, timestamp=4)
    selected = select_views(history, current)
    # 45° is 25° from 20° (skipped); the newer AP (2°) is 18° from 20° (skipped); lateral 70° (kept);
    # the old AP is 20° from current (skipped).
    assert alphas(selected) == [20.0, 90.0]
    selected = select_views(history, view(-40, timestamp=4))
    # -40: 45 is 85° away (kept); 2 is 42° from -40 and 43° from 45 (kept); 90 is 50°, 45°, 88° (kept).
    assert alphas(selected) == [-40.0, 45.0, 2.0, 90.0]


def test_opposite_views_are_the_same_line():
    # AP and PA (alpha 180) view along one line: 0° apart, so only the most recent is used.
    ap, pa = view(0, timestamp=1.0), view(180, timestamp=2.0)
    current = view(90, timestamp=3.0)
    assert select_views([ap, pa], current) == [current, pa]


def test_max_views_stops_selection():
    history = [view(a, timestamp=t) for t, a in enumerate([0, 30, 60, 90, 120, 150])]
    current = view(15, timestamp=10.0)
    assert alphas(select_views(history, current, min_separation=10, max_views=3)) == [15.0, 150.0, 120.0]
    assert select_views(history, current, max_views=1) == [current]


def test_dedupe_takes_over_below_min_separation():
    history = [view(0, timestamp=0), view(6, timestamp=1), view(12, timestamp=2)]
    current = view(24, timestamp=3)
    assert alphas(select_views(history, current, min_separation=0, dedupe=10)) == [24.0, 12.0, 0.0]
    assert alphas(select_views(history, current, min_separation=0, dedupe=0)) == [24.0, 12.0, 6.0, 0.0]
    assert alphas(select_views(history, current, min_separation=5, dedupe=5)) == [24.0, 12.0, 6.0, 0.0]


def test_current_in_history_is_not_repeated():
    ap = view(0, timestamp=1.0, view_id=7)
    current = view(90, timestamp=2.0, view_id=8)
    assert select_views([ap, current], current) == [current, ap]
    same_id = View(None, current.camera, timestamp=2.0, view_id=8)
    assert select_views([ap, same_id], current, min_separation=0, dedupe=0) == [current, ap]
    # With zero thresholds a repeated object still counts once.
    assert select_views([ap, ap], current, min_separation=0, dedupe=0) == [current, ap]
    # Two objects with one view_id: only the last listed is considered.
    first, again = view(0, view_id=5), view(45, view_id=5)
    assert select_views([first, again], view(90), min_separation=0, dedupe=0)[1:] == [again]


def test_current_timestamp_plays_no_part():
    newer = view(90, timestamp=100.0)
    current = view(0, timestamp=1.0)
    assert select_views([newer], current) == [current, newer]


def test_empty_history():
    current = view(10)
    assert select_views([], current) == [current]


def test_direction_center_differs_from_principal_on_a_slid_detector():
    # A Loop-X-like panel slid 200 mm along u: the image-centre ray is tilted by atan(200 / 1020) ≈ 11°
    # from the principal axis, which is the same as the AP's.
    slid = view(0, detector_offset=(200.0, 0.0), timestamp=2.0)
    ap = view(0, timestamp=1.0)
    expected = math.degrees(math.atan2(200.0, 1020.0))
    assert float(angle_between(slid.camera, ap.camera)) == pytest.approx(expected, abs=1e-9)
    assert select_views([ap], slid, min_separation=5, dedupe=0) == [slid, ap]
    assert select_views([ap], slid, min_separation=5, dedupe=0, direction="principal") == [slid]


def test_mixed_timestamps_raise():
    with pytest.raises(ValueError, match="history: expected either every view or no view"):
        select_views([view(0, timestamp=1.0), view(90)], view(45))
    # Only the candidates matter: the current view may lack a timestamp.
    assert len(select_views([view(0, timestamp=1.0)], view(45))) == 2


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"min_separation": -1}, "min_separation: expected an angle"),
        ({"min_separation": 91}, "min_separation: expected an angle"),
        ({"min_separation": float("nan")}, "min_separation: expected an angle"),
        ({"dedupe": 100}, "dedupe: expected an angle"),
        ({"max_views": 0}, "max_views: expected an integer >= 1"),
        ({"max_views": 2.0}, "max_views: expected an integer >= 1"),
        ({"direction": "up"}, "direction: expected 'center' or 'principal'"),
    ],
)
def test_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        select_views([view(0)], view(90), **kwargs)


def test_bad_types():
    with pytest.raises(TypeError, match="current: expected a View"):
        select_views([], POSE.camera())
    with pytest.raises(TypeError, match=r"history\[1\]: expected a View"):
        select_views([view(0), "lateral"], view(90))
    with pytest.raises(TypeError, match="history: expected a sequence of View"):
        select_views(view(0), view(90))


# ---------------------------------------------------------------------------------------- properties
@st.composite
def scenes(draw):
    """Histories built to break the rule: coarse 5° angles (exact ties at the thresholds), near-duplicates
    a few degrees apart, repeated timestamps, repeated objects, the current view itself (or an equal
    `view_id`) inside the history, and `max_views` down to 1."""
    n = draw(st.integers(0, 9))
    timed = draw(st.booleans())
    angle = st.integers(-36, 36).map(lambda a: 5.0 * a)
    tilt = st.integers(-12, 12).map(lambda b: 5.0 * b)
    history, specs = [], []
    for i in range(n):
        t = float(draw(st.integers(0, 5))) if timed else None
        if specs and draw(st.integers(0, 3)) == 0:  # a near-duplicate of an earlier view, 1-4° away
            a, b = specs[draw(st.integers(0, len(specs) - 1))]
            a += draw(st.sampled_from([-4.0, -2.5, -1.0, 1.0, 2.5, 4.0]))
            a = a - 360.0 if a > 180.0 else a + 360.0 if a < -180.0 else a  # same line, valid DICOM angle
        else:
            a, b = draw(angle), draw(tilt)
        specs.append((a, b))
        history.append(view(a, b, timestamp=t, view_id=i))
    current = view(draw(angle), draw(tilt), timestamp=None, view_id="current")
    if history and draw(st.booleans()):  # the same object listed twice
        history.insert(draw(st.integers(0, len(history))), history[draw(st.integers(0, len(history) - 1))])
    inserted = draw(st.sampled_from(["no", "object", "view_id"]))
    if inserted != "no":
        t = float(draw(st.integers(0, 5))) if timed else None
        twin = current if inserted == "object" else View(None, current.camera, timestamp=t, view_id="current")
        history.insert(draw(st.integers(0, len(history))), twin)
    params = {
        "min_separation": draw(st.sampled_from([0.0, 10.0, 25.0, 30.0, 45.0])),
        "dedupe": draw(st.sampled_from([0.0, 10.0, 20.0])),
        "max_views": draw(st.integers(1, 5)),
    }
    return history, current, params


def line_angle(a: View, b: View) -> float:
    """Acute angle (degrees) between two C-arm views' lines, from their poses' DICOM angles alone: the
    isocentre-to-detector direction is (sin α cos β, -cos α cos β, sin β) (a detector-centred principal
    point, so the image-centre ray is this line)."""
    def direction(v: View) -> np.ndarray:
        alpha, beta = (math.radians(x) for x in v.metadata["angles"])
        return np.array([math.sin(alpha) * math.cos(beta), -math.cos(alpha) * math.cos(beta), math.sin(beta)])

    cosine = min(1.0, abs(float(direction(a) @ direction(b))))
    return math.degrees(math.acos(cosine))


def reference_selection(history: list[View], current: View, min_separation, dedupe, max_views) -> list[View]:
    """The documented rule, written as plainly as possible (independent angles, explicit sort keys)."""
    kept: dict[object, tuple[int, View]] = {}  # identity -> (last position, view)
    for position, v in enumerate(history):
        if v is current or (v.view_id is not None and v.view_id == current.view_id):
            continue
        key = ("id", v.view_id) if v.view_id is not None else ("object", id(v))
        kept[key] = (position, v)
    entries = list(kept.values())
    if entries and entries[0][1].timestamp is not None:
        entries.sort(key=lambda e: (e[1].timestamp, e[0]), reverse=True)
    else:
        entries.sort(key=lambda e: e[0], reverse=True)
    threshold = max(min_separation, dedupe)
    chosen = [current]
    for _, v in entries:
        if len(chosen) == max_views:
            break
        if min(line_angle(v, c) for c in chosen) >= threshold - 1e-6:
            chosen.append(v)
    return chosen


def candidates(history: list[View], current: View) -> list[View]:
    """Reference recency order of the distinct candidates (most recent first)."""
    return reference_selection(history, current, 0.0, 0.0, 10**6)[1:]


@settings(max_examples=60, deadline=None)
@given(scenes())
def test_selection_matches_the_plain_reference(scene):
    history, current, params = scene
    listed = list(history)
    selected = select_views(history, current, **params)
    assert history == listed and all(a is b for a, b in zip(history, listed))  # history not reordered
    expected = reference_selection(history, current, **params)
    assert [id(v) for v in selected] == [id(v) for v in expected]


@settings(max_examples=60, deadline=None)
@given(scenes())
def test_selection_properties(scene):
    history, current, params = scene
    threshold = max(params["min_separation"], params["dedupe"])
    tol = 1e-6
    selected = select_views(history, current, **params)
    order = candidates(history, current)
    rank = {id(v): r for r, v in enumerate(order)}

    assert selected[0] is current
    assert 1 <= len(selected) <= params["max_views"]
    assert len({id(v) for v in selected}) == len(selected)
    assert len({v.view_id for v in selected}) == len(selected)  # the current view is never repeated
    assert all(any(v is h for h in history) for v in selected[1:])
    # Pairwise separation.
    for i in range(len(selected)):
        for j in range(i):
            assert line_angle(selected[i], selected[j]) >= threshold - tol
    # Newest first among the selected.
    ranks = [rank[id(v)] for v in selected[1:]]
    assert ranks == sorted(ranks)
    full = len(selected) == params["max_views"]
    last_rank = ranks[-1] if ranks else -1
    for cand in order:
        if any(cand is s for s in selected):
            continue
        newer_selected = [current] + [s for s in selected[1:] if rank[id(s)] < rank[id(cand)]]
        blocked = any(line_angle(cand, s) < threshold + tol for s in newer_selected)
        # Recency: a dropped view is within the threshold of a newer selected view, or came after the
        # selection was full.
        assert blocked or (full and rank[id(cand)] > last_rank)
        # Maximality: nothing dropped could still be added.
        if not full:
            assert any(line_angle(cand, s) < threshold + tol for s in selected)


@settings(max_examples=30, deadline=None)
@given(scenes(), st.floats(-180, 180), st.floats(-60, 60))
def test_invariant_under_a_rigid_motion_of_all_cameras(scene, yaw, pitch):
    history, current, params = scene
    rotation = torch.tensor(_rotation(yaw, pitch), dtype=torch.float64)
    motion = torch.eye(4, dtype=torch.float64)
    motion[:3, :3] = rotation
    motion[:3, 3] = torch.tensor([10.0, -20.0, 30.0], dtype=torch.float64)

    def moved(v: View) -> View:
        return View(None, v.camera.in_frame(motion), timestamp=v.timestamp, view_id=v.view_id)

    expected = [v.view_id for v in select_views(history, current, **params)]
    got = [v.view_id for v in select_views([moved(v) for v in history], moved(current), **params)]
    # Rotating every camera together keeps every angle up to ~1e-13° of rounding; a decision could only
    # flip for an angle within that of threshold - 1e-6°, which the 5° grid of the scenes does not produce.
    assert got == expected


def _rotation(yaw: float, pitch: float) -> list[list[float]]:
    a, b = math.radians(yaw), math.radians(pitch)
    rz = [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]]
    rx = [[1.0, 0.0, 0.0], [0.0, math.cos(b), -math.sin(b)], [0.0, math.sin(b), math.cos(b)]]
    return [[sum(rz[i][k] * rx[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def test_view_validation():
    camera = POSE.camera()
    with pytest.raises(TypeError, match="camera: expected a Camera"):
        View(None, "AP")
    with pytest.raises(ValueError, match="camera: expected an unbatched Camera"):
        View(None, type(camera).stack([camera, camera]))
    with pytest.raises(TypeError, match=r"image: expected a torch.Tensor"):
        View([[0.0]], camera)
    with pytest.raises(ValueError, match=r"image: expected shape \(H, W\) or \(C, H, W\)"):
        View(torch.zeros(8), camera)
    with pytest.raises(ValueError, match=r"image: expected \(H, W\) = \(8, 8\) to match camera.image_size"):
        View(torch.zeros(3, 8, 9), camera)
    for bad in (float("nan"), float("inf"), True, "12:00"):
        with pytest.raises(ValueError, match="timestamp: expected a finite number of seconds or None"):
            View(None, camera, timestamp=bad)
    assert View(None, camera, timestamp=np.float32(2.5)).timestamp == 2.5  # numpy scalars are numbers
    with pytest.raises(TypeError, match="pose: expected a CArmPose or None"):
        View(None, camera, pose="AP")
    image = torch.rand(2, 8, 8)
    assert View(image, camera).image is image and View(image, camera).image_size == (8, 8)
