"""The Python examples in docs/python-api.md run as written (a worked custom skeleton and a
custom operator)."""

from __future__ import annotations

import os
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_python_api_examples_run(monkeypatch, capsys) -> None:
    text = (ROOT / "docs" / "python-api.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 5
    monkeypatch.chdir(ROOT)
    namespace: dict = {"__name__": "docs_example"}
    try:
        for block in blocks:
            exec(compile(block, "docs/python-api.md", "exec"), namespace)  # noqa: S102
    finally:
        from lgpforce.operators import _REGISTRY

        _REGISTRY["nut"].pop("lift", None)  # leave the registry as other tests expect it
    out = capsys.readouterr().out
    assert "solved in" in out and "bottle-table limit surface" in out
    assert os.path.exists("/tmp/bottle_second_arm.json")
