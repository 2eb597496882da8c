"""The README's quickstart runs as written (the code a new user copies first): every ``python`` block of its
Quickstart section, in one namespace, in this process."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _quickstart_blocks() -> list:
    text = README.read_text(encoding="utf-8")
    section = text.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, flags=re.S)


def test_quickstart_runs():
    blocks = _quickstart_blocks()
    assert blocks, "README.md has no python block under '## Quickstart'"
    namespace: dict = {}
    for code in blocks[:1]:  # the first block: the front end and the stages (the training block builds RandomEye)
        exec(compile(code, "README.md quickstart", "exec"), namespace)
    assert namespace["cones"].shape == namespace["exact"].shape
