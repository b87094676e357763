"""Shared bits of the benchmark scripts: where results go and how a row is recorded."""

from __future__ import annotations

import datetime
import json
import platform
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parent / "results"


def device_name() -> str:
    if torch.cuda.is_available():
        return torch.cuda.get_device_name(0)
    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def write_result(name: str, result: dict, markdown: str, out_dir: Path | None = None) -> Path:
    """Write <name>.json and <name>.md (with device and date) and print the markdown."""
    out_dir = Path(out_dir or RESULTS)
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = {"device": device_name(), "date": datetime.date.today().isoformat()}
    (out_dir / f"{name}.json").write_text(json.dumps(meta | result, indent=2))
    md = f"{markdown}\n\n_device: {meta['device']}; date: {meta['date']}_\n"
    (out_dir / f"{name}.md").write_text(md)
    print(md)
    return out_dir / f"{name}.json"
