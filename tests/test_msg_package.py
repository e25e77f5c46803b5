"""``drivers/msg`` is the ROS 2 interface package ``oralscan_msgs`` that colcon would build.

Checks package.xml (format 3, ament_cmake, rosidl group, every used package a dependency), the
CMakeLists (every .msg passed to rosidl_generate_interfaces, under a ``msg/`` relative path, with
the same dependencies) and each .msg file against the rosidl message grammar
(https://design.ros2.org/articles/legacy_interface_definition.html): field and constant names,
types, array bounds, constants of primitive types only.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from oralscan.drivers import protocol

MSG_DIR = Path(protocol.__file__).parent / "msg"

PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
              "uint32", "int64", "uint64", "string", "wstring"}
_FIELD_NAME = re.compile(r"^[a-z](?!.*__)[a-z0-9_]*(?<!_)$")
_CONST_NAME = re.compile(r"^[A-Z](?!.*__)[A-Z0-9_]*(?<!_)$")
_TYPE = re.compile(r"^(?:(?P<pkg>[a-z][a-z0-9_]*)/)?(?P<name>[A-Za-z][A-Za-z0-9]*)"
                   r"(?:<=(?P<strbound>\d+))?(?P<array>\[(?:<=)?\d*\])?$")


def _msg_files() -> list[Path]:
    return sorted(MSG_DIR.glob("*.msg"))


def _check_msg(path: Path, msg_dir: Path = MSG_DIR) -> set[str]:
    """Raise AssertionError naming the line that breaks the grammar; return the packages used."""
    assert re.match(r"^[A-Z][A-Za-z0-9]*$", path.stem), f"{path.name}: type names are CamelCase"
    used: set[str] = set()
    names: set[str] = set()
    for n, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.split("#", 1)[0].strip() if not re.match(r"^\s*string\s+\w+\s*=", raw) else raw.strip()
        if not line:
            continue
        where = f"{path.name}:{n}: {raw.strip()!r}"
        parts = line.split(None, 1)
        assert len(parts) == 2, f"{where}: expected '<type> <name>'"
        typ, rest = parts
        m = _TYPE.match(typ)
        assert m, f"{where}: bad type {typ!r}"
        if m["pkg"] or m["name"] not in PRIMITIVES:
            assert m["name"][0].isupper(), f"{where}: message type names are CamelCase"
        if m["pkg"]:
            used.add(m["pkg"])
        else:
            assert m["name"] in PRIMITIVES or (msg_dir / f"{m['name']}.msg").exists(), f"{where}: unknown type"
        if m["strbound"]:
            assert m["name"] in ("string", "wstring"), f"{where}: only strings take <=N"
        if "=" in rest and not re.match(r"^\w+\s+\S", rest):           # constant: NAME=value
            name, value = (s.strip() for s in rest.split("=", 1))
            assert _CONST_NAME.match(name), f"{where}: constant names are UPPER_CASE"
            assert m["name"] in PRIMITIVES and not m["array"] and not m["pkg"], f"{where}: constants are primitive"
            if m["name"].startswith(("int", "uint")):
                assert re.match(r"^-?\d+$", value), f"{where}: integer constant"
        else:
            name = rest.split(None, 1)[0]
            assert _FIELD_NAME.match(name), f"{where}: field names are lower_snake_case"
        assert name not in names, f"{where}: duplicate name {name}"
        names.add(name)
    return used


def test_every_msg_follows_the_rosidl_grammar_and_parses():
    files = _msg_files()
    assert files
    for path in files:
        _check_msg(path)
        # and the rosbags parser (what the bus uses) reads it under the package's name
        assert f"oralscan_msgs/msg/{path.stem}" in protocol.typestore().fielddefs


def test_package_xml_is_an_interface_package():
    root = ET.parse(MSG_DIR / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == "oralscan_msgs" == protocol._PROJECT_PACKAGE
    assert re.match(r"^\d+\.\d+\.\d+$", root.findtext("version") or "")
    assert root.findtext("description") and root.findtext("license")
    assert root.find("maintainer") is not None and root.find("maintainer").get("email")
    buildtool = {e.text for e in root.findall("buildtool_depend")}
    assert {"ament_cmake", "rosidl_default_generators"} <= buildtool
    assert "rosidl_default_runtime" in {e.text for e in root.findall("exec_depend")}
    assert root.findtext("member_of_group") == "rosidl_interface_packages"
    assert root.findtext("export/build_type") == "ament_cmake"
    depends = {e.text for e in root.findall("depend")} | {e.text for e in root.findall("build_depend")}
    used = set().union(*(_check_msg(p) for p in _msg_files()))
    assert used <= depends, f"package.xml lacks <depend> on {sorted(used - depends)}"


def test_cmakelists_generates_every_msg_with_its_dependencies():
    text = (MSG_DIR / "CMakeLists.txt").read_text(encoding="utf-8")
    assert re.search(r"^project\(oralscan_msgs\)", text, re.M)
    call = re.search(r"rosidl_generate_interfaces\(\$\{PROJECT_NAME\}(.*?)\)", text, re.S)
    assert call, "no rosidl_generate_interfaces(${PROJECT_NAME} ...)"
    listed = re.findall(r'"\$\{ORALSCAN_MSGS_BASE\}:(msg/[A-Za-z0-9]+\.msg)"', call[1])
    assert sorted(listed) == [f"msg/{p.name}" for p in _msg_files()]
    # the tuple base is the parent of drivers/msg, so base + relative path is each file
    for rel in listed:
        assert (MSG_DIR.parent / rel).is_file()
    deps = set(re.search(r"DEPENDENCIES([^\n]*)", call[1])[1].split())
    used = set().union(*(_check_msg(p) for p in _msg_files()))
    assert used <= deps
    for pkg in used | {"ament_cmake", "rosidl_default_generators"}:
        assert f"find_package({pkg} REQUIRED)" in text
    assert "ament_package()" in text


@pytest.mark.parametrize("bad", ["float64 Value", "uint8 lower=1", "geometry_msgs/point p", "int32 x__y",
                                 "float64[ ] xs", "Mystery thing"])
def test_the_grammar_check_refuses_bad_lines(tmp_path, bad):
    path = tmp_path / "Bad.msg"
    path.write_text(bad + "\n")
    with pytest.raises(AssertionError):
        _check_msg(path, tmp_path)
