"""The helper scripts under scripts/ that the device workflow relies on."""

import importlib.util
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_slim_wheel_drops_the_named_files_and_their_record_lines(tmp_path):
    """scripts/slim_wheel.py keeps every other member byte for byte, removes the dropped ones from RECORD (so pip
    does not look for them) and replaces the wheel only once the new one is written."""
    slim = _script("slim_wheel")
    wheel = tmp_path / "pkg-1.0-py3-none-any.whl"
    members = {"pkg/__init__.py": b"x = 1\n", "pkg/docs/big.html": b"<p>" * 1000, "pkg/tests/test_a.py": b"pass\n",
               "pkg-1.0.dist-info/METADATA": b"Name: pkg\n"}
    record = "".join(f"{n},,\n" for n in members) + "pkg-1.0.dist-info/RECORD,,\n"
    with zipfile.ZipFile(wheel, "w") as z:
        for n, data in members.items():
            z.writestr(n, data)
        z.writestr("pkg-1.0.dist-info/RECORD", record)
    before, after = slim.slim(wheel, ("pkg/docs/", "pkg/tests/"))
    assert after < before and not (tmp_path / (wheel.name + ".tmp")).exists()
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        assert names == {"pkg/__init__.py", "pkg-1.0.dist-info/METADATA", "pkg-1.0.dist-info/RECORD"}
        assert z.read("pkg/__init__.py") == b"x = 1\n"
        kept = z.read("pkg-1.0.dist-info/RECORD").decode().splitlines()
    assert [line.split(",")[0] for line in kept] == ["pkg/__init__.py", "pkg-1.0.dist-info/METADATA",
                                                      "pkg-1.0.dist-info/RECORD"]
    with pytest.raises(SystemExit):  # not a wheel: refused before anything is written
        import sys

        argv, sys.argv = sys.argv, ["slim_wheel.py", str(tmp_path / "nothing.whl"), "--drop", "x/"]
        try:
            slim.main()
        finally:
            sys.argv = argv
