"""fluorotwin.io.documents on hostile or broken files: archive ownership, paths, special files, fuzzing."""

from __future__ import annotations

import json
import os
import zipfile

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fluorotwin import io
from fluorotwin.geometry.carm import MOBILE_CARM
from fluorotwin.views import View


def _views(seed: int = 0, n: int = 2) -> list[View]:
    views = []
    for i in range(n):
        pose = MOBILE_CARM.binned(128).replace(alpha=40.0 * i)
        image = torch.rand(*pose.image_size, generator=torch.Generator().manual_seed(100 * seed + i))
        views.append(View(image, pose.camera(), timestamp=float(i), view_id=f"s{seed}v{i}", pose=pose))
    return views


def _same_images(a: list[View], b: list[View]) -> bool:
    return all(torch.equal(x.image, y.image) for x, y in zip(a, b, strict=True))


# ---------------------------------------------------------------------------------------------- saving
def test_every_document_owns_its_archive(tmp_path):
    first, second = _views(1), _views(2)
    # Before: both wrote x.npz, so x.txt silently loaded the images of x.json.
    io.save_json(first, tmp_path / "x.txt")
    io.save_json(second, tmp_path / "x.json")
    assert (tmp_path / "x.txt.npz").is_file() and (tmp_path / "x.json.npz").is_file()
    assert io.archive_path(tmp_path / "x.txt") == tmp_path / "x.txt.npz"
    assert _same_images(io.load_json(tmp_path / "x.txt"), first)
    assert _same_images(io.load_json(tmp_path / "x.json"), second)


def test_saving_again_replaces_the_documents_own_archive(tmp_path):
    io.save_json(_views(1), tmp_path / "s.json")
    again = _views(3)
    io.save_json(again, tmp_path / "s.json")
    assert _same_images(io.load_json(tmp_path / "s.json"), again)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.json", "s.json.npz"]  # no temporary left


@pytest.mark.parametrize("name", ["x.npz", "X.NPZ", "s.json.npz"])
def test_an_archive_name_is_refused_as_target(tmp_path, name):
    with pytest.raises(ValueError, match=r"path: expected a JSON file name, got the archive name"):
        io.save_json(_views(), tmp_path / name)
    assert list(tmp_path.iterdir()) == []


def test_a_file_the_save_did_not_write_is_never_overwritten(tmp_path):
    mine = tmp_path / "s.json.npz"
    mine.write_bytes(b"my own data")
    with pytest.raises(io.DocumentError, match=r"s\.json\.npz.*not written by save_json"):
        io.save_json(_views(), tmp_path / "s.json")
    assert mine.read_bytes() == b"my own data" and not (tmp_path / "s.json").exists()
    # Nor another document's archive renamed to look like this one's.
    io.save_json(_views(1), tmp_path / "other.json")
    os.replace(tmp_path / "other.json.npz", tmp_path / "t.json.npz")
    with pytest.raises(io.DocumentError, match=r"not written by save_json for 't\.json'"):
        io.save_json(_views(2), tmp_path / "t.json")


def test_a_special_file_as_target_is_refused(tmp_path):
    (tmp_path / "d.json").mkdir()
    with pytest.raises(io.DocumentError, match="is a directory"):
        io.save_json(_views(), tmp_path / "d.json")


# ---------------------------------------------------------------------------------------------- loading
def _document(tmp_path):
    path = io.save_json(_views(), tmp_path / "doc.json")
    return path, json.loads(path.read_text())


@pytest.mark.parametrize("file", ["../doc.json.npz", "/etc/passwd", "sub/doc.json.npz", "..", ""])
def test_image_paths_outside_the_folder_are_refused(tmp_path, file):
    path, document = _document(tmp_path)
    document["data"]["views"][0]["image"]["file"] = file
    path.write_text(json.dumps(document))
    with pytest.raises(io.DocumentError, match=rf"{path}: data\.views\[0\]\.image\.file"):
        io.load_json(path)


def test_a_symbolic_link_out_of_the_folder_is_refused(tmp_path):
    inner = tmp_path / "inner"
    inner.mkdir()
    path = io.save_json(_views(), inner / "doc.json")
    os.replace(inner / "doc.json.npz", tmp_path / "elsewhere.npz")
    (inner / "doc.json.npz").symlink_to(tmp_path / "elsewhere.npz")
    with pytest.raises(io.DocumentError, match="resolves outside the JSON file's folder"):
        io.load_json(path)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes are POSIX")
def test_named_pipes_are_never_opened(tmp_path):
    path, _ = _document(tmp_path)
    (tmp_path / "doc.json.npz").unlink()
    os.mkfifo(tmp_path / "doc.json.npz")  # before: np.load blocked forever waiting for a writer
    message = r"data\.views\[0\]\.image\.file: expected a regular file, got a named pipe"
    with pytest.raises(io.DocumentError, match=message):
        io.load_json(path)
    os.mkfifo(tmp_path / "pipe.json")
    with pytest.raises(io.DocumentError, match="expected a regular file, got a named pipe"):
        io.load_json(tmp_path / "pipe.json")
    with pytest.raises(io.DocumentError, match="named pipe"):
        io.load_session(tmp_path / "pipe.json", lambda view, prompts: None)


def test_a_missing_archive_is_both_a_value_and_a_file_not_found_error(tmp_path):
    path, _ = _document(tmp_path)
    (tmp_path / "doc.json.npz").unlink()
    message = rf"{path}: data\.views\[0\]\.image\.file: no such file"
    with pytest.raises(io.ArchiveNotFoundError, match=message):
        io.load_json(path)
    assert issubclass(io.ArchiveNotFoundError, ValueError) and issubclass(io.ArchiveNotFoundError,
                                                                           FileNotFoundError)


def test_an_archive_of_other_images_is_refused(tmp_path):
    path, _ = _document(tmp_path)
    other = io.save_json([View(torch.zeros(3, 5), MOBILE_CARM.replace(pixels=(3, 5)).camera())],
                         tmp_path / "other.json")
    os.replace(tmp_path / "other.json.npz", tmp_path / "doc.json.npz")
    assert other.exists()
    with pytest.raises(io.DocumentError, match=r"data\.views\[0\]\.image: array 'image_0'.*another document"):
        io.load_json(path)


def test_raw_errors_become_document_errors_naming_file_and_key(tmp_path):
    path, document = _document(tmp_path)
    broken = json.loads(json.dumps(document))
    broken["data"]["views"][1]["camera"]["camera_from_world"][0][0] = [2.0, 0.0, 0.0, 0.0]  # not a rotation
    path.write_text(json.dumps(broken))
    with pytest.raises(io.DocumentError, match=rf"{path}: data\.views\[1\]: .*camera_from_world"):
        io.load_json(path)
    broken = json.loads(json.dumps(document))
    broken["data"]["views"][0]["image"]["key"] = "nope"  # before: a raw KeyError
    path.write_text(json.dumps(broken))
    message = r"data\.views\[0\]\.image\.key: the archive .* no array 'nope'"
    with pytest.raises(io.DocumentError, match=message):
        io.load_json(path)
    (tmp_path / "doc.json.npz").write_bytes(b"PK\x03\x04 not a zip")  # before: a raw BadZipFile
    path.write_text(json.dumps(document))
    with pytest.raises(io.DocumentError, match=rf"{path}: data\.views\[0\]\.image: cannot read"):
        io.load_json(path)


# ---------------------------------------------------------------------------------------------- fuzzing
@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz")
    views = _views(n=2)
    path = io.save_json(views, folder / "doc.json")
    return path, path.read_bytes(), (folder / "doc.json.npz").read_bytes(), views


def _load_or_document_error(path, views):
    try:
        loaded = io.load_json(path)
    except ValueError as error:  # DocumentError, the documented one
        assert isinstance(error, io.DocumentError), type(error)
        assert str(path) in str(error)
        return
    if isinstance(loaded, list) and all(isinstance(v, View) for v in loaded) and len(loaded) == len(views):
        for a, b in zip(loaded, views, strict=True):
            assert a.image is None or a.image.shape == b.image.shape


mutation = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0, 1)),
    st.tuples(st.just("flip"), st.floats(0, 1), st.integers(0, 7)),
)


def _mutate(data: bytes, change) -> bytes:
    position = min(int(change[1] * len(data)), len(data) - 1)
    if change[0] == "truncate":
        return data[:position]
    flipped = bytearray(data)
    flipped[position] ^= 1 << change[2]
    return bytes(flipped)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(change=mutation)
def test_fuzzed_documents_raise_only_document_errors(saved, change):
    path, text, archive, views = saved
    path.write_bytes(_mutate(text, change))
    (path.parent / "doc.json.npz").write_bytes(archive)
    _load_or_document_error(path, views)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(change=mutation)
def test_fuzzed_archives_raise_or_give_back_the_same_images(saved, change):
    path, text, archive, views = saved
    path.write_bytes(text)
    (path.parent / "doc.json.npz").write_bytes(_mutate(archive, change))
    try:
        loaded = io.load_json(path)
    except io.DocumentError as error:
        assert str(path) in str(error)
        return
    # A flip the zip format ignores (a timestamp, say) may load: then the images are the saved ones,
    # never silently different pixels (every member is CRC-checked).
    assert _same_images(loaded, views)


json_values = st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30), st.floats(allow_nan=False),
                        st.text(max_size=5), st.lists(st.integers(), max_size=3), st.just({"a": 1}))


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _paths(value, (*prefix, key))
    elif isinstance(node, list):
        for index, value in enumerate(node):
            yield from _paths(value, (*prefix, index))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.integers(0, 10**6), value=json_values)
def test_wrong_typed_values_raise_only_document_errors(saved, where, value):
    path, text, archive, views = saved
    document = json.loads(text)
    keys = list(_paths(document))[1:]
    *parents, last = keys[where % len(keys)]
    node = document
    for key in parents:
        node = node[key]
    node[last] = value
    path.write_text(json.dumps(document))
    (path.parent / "doc.json.npz").write_bytes(archive)
    _load_or_document_error(path, views)


def test_the_archive_names_its_owner(tmp_path):
    path = io.save_json(_views(), tmp_path / "a.json")
    with zipfile.ZipFile(tmp_path / "a.json.npz") as archive:
        assert sorted(archive.namelist()) == ["fluorotwin_owner.npy", "image_0.npy", "image_1.npy"]
    with np.load(tmp_path / "a.json.npz") as archive:
        assert str(archive["fluorotwin_owner"]) == path.name


def test_bad_session_settings_fail_at_load_not_at_the_first_localization(tmp_path):
    from fluorotwin.twin import DigitalTwin

    def segmenter(view, prompts):
        return torch.zeros(len(prompts), 8, 8)

    twin = DigitalTwin(segmenter)
    path = io.save_session(twin, tmp_path / "session.json")
    document = json.loads(path.read_text())
    document["data"]["max_views"] = 0
    path.write_text(json.dumps(document))
    with pytest.raises(io.DocumentError, match=r"session\.json.*max_views: expected an integer >= 1, got 0"):
        io.load_session(path, segmenter)


def test_an_image_larger_than_its_camera_or_the_limit_is_refused_before_decompressing(tmp_path, monkeypatch):
    """A small hand-edited archive can expand to gigabytes: the document's shape must be the camera's
    image size, and an image over MAX_IMAGE_BYTES is refused from the .npy header alone."""
    from fluorotwin.io import documents

    views = _views()
    io.save_json(views, tmp_path / "s.json")
    text = json.loads((tmp_path / "s.json").read_text())
    size = list(views[0].camera.image_size)

    def image_refs(node):
        if isinstance(node, dict):
            if "shape" in node and "key" in node:
                yield node
            for value in node.values():
                yield from image_refs(value)
        elif isinstance(node, list):
            for value in node:
                yield from image_refs(value)

    ref = next(image_refs(text))
    assert ref["shape"][-2:] == size
    ref["shape"] = [4 * n for n in size]
    (tmp_path / "s.json").write_text(json.dumps(text))
    with pytest.raises(io.DocumentError, match=r"shape: expected \(H, W\) = .* \(the camera's image_size\)"):
        io.load_json(tmp_path / "s.json")
    io.save_json(views, tmp_path / "s.json")
    monkeypatch.setattr(documents, "MAX_IMAGE_BYTES", 100)
    with pytest.raises(io.DocumentError, match="above MAX_IMAGE_BYTES"):
        io.load_json(tmp_path / "s.json")


def test_non_finite_metadata_is_refused_at_save(tmp_path):
    """JSON has no NaN: it would come back as null, breaking the exact round trip."""
    view = _views(n=1)[0]
    for metadata in ({"kvp": float("nan")}, {"dose": [1.0, float("inf")]}, {"a": {"b": float("-inf")}}):
        with pytest.raises(ValueError, match=r"metadata\[.*: expected a finite number"):
            io.save_json(View(view.image, view.camera, 0.0, "v", None, metadata), tmp_path / "v.json")


def test_a_hand_edited_localization_that_contradicts_itself_is_refused(tmp_path):
    from fluorotwin.segment import OracleSegmenter
    from fluorotwin.twin import DigitalTwin
    from tests.segment.spheres import GridSpheres, make_views

    twin = DigitalTwin(OracleSegmenter(GridSpheres()))
    for view in make_views(3, 64):
        twin.add(view)
    io.save_json(twin.localize("L4"), tmp_path / "loc.json")
    original = json.loads((tmp_path / "loc.json").read_text())
    assert io.load_json(tmp_path / "loc.json").mode == "3d"
    edits = {
        "sigmas_mm": lambda d: d["data"]["uncertainty"].update(sigmas_mm=[-7.5, 2.0, 1.0]),
        "axes": lambda d: d["data"]["uncertainty"].update(axes=[[0.0] * 3] * 3),
        "box_confidence": lambda d: d["data"].update(box_confidence=7.0),
        "3d": lambda d: d["data"].update(bbox=None),
        "mode": lambda d: d["data"].update(mode="4d"),
    }
    for name, edit in edits.items():
        document = json.loads(json.dumps(original))
        edit(document)
        (tmp_path / "bad.json").write_text(json.dumps(document))
        with pytest.raises((io.DocumentError, ValueError)):  # the edit named `name` must be refused
            io.load_json(tmp_path / "bad.json")
        assert name in edits
