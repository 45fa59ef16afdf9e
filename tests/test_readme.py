"""The README's Python example runs as written and does what it says."""
import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_python_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "README has no python example"
    ns: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), ns)   # noqa: S102 - our own documentation
    assert abs(ns["result"].signal("pos")[:, -1].mean() - 1.0) < 0.05


def test_readme_has_exactly_two_setup_commands():
    text = README.read_text()
    setup = text.split("## Set-up", 1)[1].split("## ", 1)[0]
    cmds = re.findall(r"```bash\n(.*?)```", setup, re.S)
    assert len(cmds) == 2 and "pip install" in cmds[0] and "hocp run" in cmds[0] and "pytest" in cmds[1]
