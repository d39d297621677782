"""The README's Python code blocks run as written on the CPU, in order as one session, twice in the same folder."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


@pytest.mark.slow
def test_readme_python_blocks_run_twice_on_the_cpu(tmp_path, monkeypatch):
    blocks = _blocks()
    assert len(blocks) >= 3, "the README lost its Python examples"
    monkeypatch.chdir(tmp_path)
    for run in range(2):
        session: dict = {"__name__": f"readme_{run}"}
        for i, code in enumerate(blocks):
            try:
                exec(compile(code, f"README.md block {i + 1}", "exec"), session)
            except Exception as exc:  # name the block that failed
                raise AssertionError(f"README.md Python block {i + 1} failed on run {run + 1}: {exc!r}") from exc
    assert (tmp_path / "skin.npz").is_file() and (tmp_path / "data" / "small").is_dir()
    result = session["result"]
    assert result.summary["n_worlds"] == 8 and len(result.worlds) == 8
