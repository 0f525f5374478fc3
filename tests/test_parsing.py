"""Every parser boundary: a truncated file and a file of the wrong type give one PdxError naming the
file and the place, and nothing the libraries print reaches the terminal."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import trimesh
from conftest import SAMPLE

from pipelines.calibration.inputs import load_depth, load_intrinsics, load_mask, load_mesh, load_rgb
from pipelines.config_files import read_mapping
from pipelines.errors import PdxError
from pipelines.geometry.hand_model import load_hand
from pipelines.ingest.extrinsics import load_extrinsics
from pipelines.ingest.mcap_io import list_topics
from pipelines.parsing import library_output_captured
from pipelines.run import run_pipeline

PNG = SAMPLE / "object" / "view0" / "depth.png"


def _truncated(src: Path, folder: Path, name: str) -> Path:
    data = src.read_bytes()
    out = folder / name
    out.write_bytes(data[: len(data) * 2 // 5])
    return out


def _wrong_type(folder: Path, name: str) -> Path:
    """A PNG under the format's name (an image where text or XML is expected); for PNGs, XML."""
    out = folder / name
    out.write_bytes(b"<robot name='x'></robot>\n" if name.endswith(".png") else PNG.read_bytes())
    return out


def _fails_quietly(load: Callable[[Path], object], path: Path, capfd, *fragments: str) -> str:
    capfd.readouterr()
    with pytest.raises(PdxError) as err:
        load(path)
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"{path}: "), message
    for fragment in fragments:
        assert fragment in message, message
    out = capfd.readouterr()
    assert out.out == "" and out.err == "", out
    return message


def _mesh_copy(folder: Path) -> None:
    (folder / "meshes").mkdir(exist_ok=True)
    (folder / "meshes" / "palm.obj").write_bytes((SAMPLE / "hand" / "meshes" / "palm.obj").read_bytes())


def test_urdf_truncated_and_wrong_type(tmp_path: Path, capfd) -> None:
    _mesh_copy(tmp_path)
    _fails_quietly(
        load_hand,
        _truncated(SAMPLE / "hand" / "hand.urdf", tmp_path, "t.urdf"),
        capfd,
        "not a valid URDF file: line ",
        ", column ",
    )
    _fails_quietly(
        load_hand, _wrong_type(tmp_path, "w.urdf"), capfd, "not a valid URDF file: line 1, column 1: Start tag expected"
    )
    other = tmp_path / "o.urdf"
    other.write_text("<mujoco><worldbody/></mujoco>\n")
    _fails_quietly(load_hand, other, capfd, "not a URDF file: the root element is <mujoco> (line 1), not <robot>")


def test_urdf_missing_elements_are_named(tmp_path: Path, capfd) -> None:
    text = (SAMPLE / "hand" / "hand.urdf").read_text()
    no_child = tmp_path / "c.urdf"
    start = text.index("<child ")
    no_child.write_text(text[:start] + text[text.index("/>", start) + 2 :])
    line = text[:start].rfind("<joint ")
    joint = text[line:].split('"')[1]
    _fails_quietly(load_hand, no_child, capfd, f"joint '{joint}' (line ", 'lacks <child link="…"/>')
    ghost = tmp_path / "g.urdf"
    ghost.write_text(text.replace('<parent link="', '<parent link="ghost_', 1))
    _fails_quietly(load_hand, ghost, capfd, "parent link 'ghost_")


def test_mjcf_truncated_and_wrong_type(tmp_path: Path, capfd) -> None:
    pytest.importorskip("mujoco")
    _fails_quietly(
        load_hand, _truncated(SAMPLE / "hand" / "hand.xml", tmp_path, "t.xml"), capfd, "not a valid MJCF file: line "
    )
    _fails_quietly(load_hand, _wrong_type(tmp_path, "w.xml"), capfd, "not a valid MJCF file: line 1, column 1")
    urdf = tmp_path / "u.xml"
    urdf.write_text("<robot name='x'/>\n")
    _fails_quietly(load_hand, urdf, capfd, "not a MJCF file: the root element is <robot>")


@pytest.mark.parametrize("ext", [".obj", ".ply", ".stl", ".glb"])
def test_meshes_truncated_and_wrong_type(tmp_path: Path, capfd, ext: str) -> None:
    good = tmp_path / f"good{ext}"
    trimesh.creation.box().export(good)
    _fails_quietly(load_mesh, _truncated(good, tmp_path, f"t{ext}"), capfd)
    _fails_quietly(load_mesh, _wrong_type(tmp_path, f"w{ext}"), capfd)


def test_mcap_truncated_and_wrong_type(tmp_path: Path, capfd) -> None:
    _fails_quietly(
        list_topics, _truncated(SAMPLE / "demos" / "demo0.mcap", tmp_path, "t.mcap"), capfd, "truncated or corrupt MCAP"
    )
    _fails_quietly(list_topics, _wrong_type(tmp_path, "w.mcap"), capfd, "not a valid MCAP file")


@pytest.mark.parametrize("load", [load_depth, load_mask, load_rgb])
def test_images_truncated_and_wrong_type(tmp_path: Path, capfd, load) -> None:
    # libpng prints "libpng error: Read Error" for the truncated file: captured
    _fails_quietly(load, _truncated(PNG, tmp_path, "t.png"), capfd, "cannot read image")
    _fails_quietly(load, _wrong_type(tmp_path, "w.png"), capfd, "cannot read image")


@pytest.mark.parametrize("load", [load_intrinsics, load_extrinsics])
def test_json_truncated_and_wrong_type(tmp_path: Path, capfd, load) -> None:
    src = SAMPLE / "object" / "intrinsics.json" if load is load_intrinsics else SAMPLE / "camera" / "extrinsics.json"
    _fails_quietly(load, _truncated(src, tmp_path, "t.json"), capfd, "not valid JSON: line ", ", column ")
    _fails_quietly(load, _wrong_type(tmp_path, "w.json"), capfd, "is not UTF-8 text (byte 0; a binary file?)")


def test_toml_and_yaml_truncated_and_wrong_type(tmp_path: Path, capfd) -> None:
    pipeline = _truncated(SAMPLE / "pipeline.toml", tmp_path, "p.toml")
    _fails_quietly(lambda p: list(run_pipeline(p, tmp_path / "out")), pipeline, capfd, "not valid TOML: ")
    _fails_quietly(
        lambda p: list(run_pipeline(p, tmp_path / "out")),
        _wrong_type(tmp_path, "w.toml"),
        capfd,
        "TOML file is not UTF-8 text",
    )
    config = tmp_path / "c.yaml"
    config.write_text("optim:\n  lr: [1, 2\n")
    _fails_quietly(read_mapping, config, capfd, "not valid YAML: line 3, column 1: expected ',' or ']'")
    _fails_quietly(read_mapping, _wrong_type(tmp_path, "w.yaml"), capfd, "YAML file is not UTF-8 text")
    assert not (tmp_path / "out").exists()


def test_library_output_is_captured_and_restored(capfd) -> None:
    import os

    with library_output_captured() as captured:
        os.write(2, b"native chatter\n")
        os.write(1, b"more\n")
    assert captured == ["native chatter\nmore\n"]
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "after\n"
