"""The Python examples of README.md and docs/api.md run as written: every ```python block,
in order, one fresh namespace per document, in a temporary directory holding a link to the
checkout's problems/ (the docs are read in a checkout: ``problems/point_mass.yaml``). A block
whose first line is a comment ``# not run: why`` is only compiled; each such block is listed
here with its reason, so a new one cannot slip in unnoticed."""
import re
import time
from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")

ROOT = Path(__file__).resolve().parent.parent
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)
NOT_RUN = re.compile(r"\A# not run: (.+)")
#: document -> (blocks run, reasons of the blocks not run)
EXPECTED = {
    "README.md": (2, []),
    "docs/api.md": (4, ["needs a Dask scheduler at this address, and the full Figure 6 study per point",
                        "an abridged excerpt of hocp/studies/fig6.py (relative imports, inside the package)"]),
}


def python_blocks(doc: str) -> list[str]:
    return BLOCK.findall((ROOT / doc).read_text(encoding="utf-8"))


@pytest.mark.parametrize("doc", sorted(EXPECTED))
def test_python_examples_run_as_written(doc, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "problems").symlink_to(ROOT / "problems", target_is_directory=True)
    ns: dict = {"__name__": "__docs__"}
    ran, skipped, t0 = 0, [], time.perf_counter()
    for i, code in enumerate(python_blocks(doc)):
        where = f"{doc}, python block {i + 1}"
        compiled = compile(code, where, "exec")
        reason = NOT_RUN.match(code)
        if reason:
            skipped.append(reason.group(1).strip())
            continue
        exec(compiled, ns)  # noqa: S102 - our own documentation
        ran += 1
    capsys.readouterr()
    assert (ran, skipped) == EXPECTED[doc], "a block was added, removed or marked not run: update EXPECTED"
    print(f"{doc}: {ran} blocks in {time.perf_counter() - t0:.1f} s")


def test_the_not_run_marker_only_skips_blocks_that_say_why():
    assert NOT_RUN.match("# not run: needs a cluster\nx = 1")
    assert not NOT_RUN.match("x = 1  # not run: too late")
    assert not NOT_RUN.match("# not run\nx = 1")                 # a reason is required
    assert len(python_blocks("docs/api.md")) == 6 and len(python_blocks("README.md")) == 2
