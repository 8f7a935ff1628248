"""docs/api.md's snippets run as a notebook user would copy them: every ```python block, in order,
in one namespace, from an empty folder."""

from __future__ import annotations

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[2] / "docs" / "api.md"


def test_every_snippet_of_the_api_page_runs(tmp_path, monkeypatch, capsys):
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert len(blocks) >= 5
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__api_doc__"}
    for i, code in enumerate(blocks):
        exec(compile(code, f"docs/api.md block {i + 1}", "exec"), namespace)
    out = capsys.readouterr().out
    assert "done recordings/demo" in out and "40 m nearest: 2/2 trials" in out
    assert "['nearest', 'random']" in out and "(2,)" in out
    assert (tmp_path / "recordings/demo/trials.parquet").is_file()
