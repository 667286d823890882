"""The README's "Using it from Python" example runs (on the point backend, at toy scale)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def _example() -> str:
    text = README.read_text()
    section = text.split("## Using it from Python", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_python_example_has_under_20_lines_and_runs(isolated) -> None:
    code = _example()
    lines = [ln for ln in code.splitlines() if ln.strip()]
    assert len(lines) <= 20
    small = (code.replace('load_taskset("urban")', 'load_taskset("point")')
             .replace('EnvConfig(observation="state")', 'EnvConfig(backend="point", observation="state")')
             .replace("range(20)", "range(2)").replace("steps=2000", "steps=40")
             .replace("InnerConfig(segment_steps=100)", "InnerConfig(segment_steps=10)"))
    assert small.count("point") == 2 and "range(2)" in small
    out = isolated(small + "\nprint('@@RESULT ' + __import__('json').dumps({'updates': result.updates}))\n", timeout=300)
    assert out == [{"updates": 2}]


def test_readme_is_a_short_guide_whose_links_resolve() -> None:
    text = README.read_text()
    assert len(text.splitlines()) <= 200, "the README is a user's guide: measurements go to docs/results.md"
    targets = re.findall(r"\]\(([^)#\s]+)[^)]*\)", text)
    local = [t for t in targets if not t.startswith(("http://", "https://"))]
    assert local and all((README.parent / t).exists() for t in local), [t for t in local
                                                                        if not (README.parent / t).exists()]
    for doc in ("docs/results.md", "docs/benchmarks.md", "docs/architecture.md"):
        assert doc in text
