"""Rewrite a wheel without some of its files (documentation, examples, tests), so a wheel set fits the device's
64 MiB carry beside the tree: pygame's docs, examples and tests are 6 of its 14 MB, and P1, the dream envs and
the evaluations import none of them.

    python3 scripts/slim_wheel.py .whl_p1/pygame-*.whl --drop pygame/docs/ pygame/examples/ pygame/tests/

The wheel is replaced in place (written to a temporary file beside it, then renamed); its RECORD loses the
dropped files' lines, so pip installs it as any other wheel.
"""

import argparse
import os
import zipfile
from pathlib import Path


def slim(wheel: Path, drop: tuple[str, ...]) -> tuple[int, int]:
    """Rewrite `wheel` without the members whose names start with a prefix in `drop` -> (bytes before, after)."""
    before = wheel.stat().st_size
    tmp = wheel.with_name(wheel.name + ".tmp")
    with zipfile.ZipFile(wheel) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as dst:
        for info in src.infolist():
            if info.filename.startswith(drop):
                continue
            data = src.read(info)
            if info.filename.endswith(".dist-info/RECORD"):
                kept = [line for line in data.decode().splitlines() if not line.startswith(drop)]
                data = ("\n".join(kept) + "\n").encode()
            dst.writestr(info, data)
    os.replace(tmp, wheel)
    return before, wheel.stat().st_size


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("wheels", nargs="+", type=Path)
    p.add_argument("--drop", nargs="+", required=True, help="path prefixes inside the wheel to leave out")
    args = p.parse_args()
    for w in args.wheels:
        if w.suffix != ".whl" or not w.is_file():
            p.error(f"{w}: not a wheel file (name *.whl)")
        before, after = slim(w, tuple(args.drop))
        print(f"{w.name}: {before / 1e6:.1f} MB -> {after / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
