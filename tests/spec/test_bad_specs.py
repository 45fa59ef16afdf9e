"""Every malformed spec in tests/specs/bad/ exits 2 with its YAML key path in one message,
no traceback, and no side effect. The first line of each file says what to expect:
``# expect: <exit code> <key path>``."""
import re
from pathlib import Path

import pytest

from hocp.cli import main

BAD = sorted((Path(__file__).parents[1] / "specs" / "bad").glob("*.yaml"))


def test_corpus_is_large_enough():
    assert len(BAD) >= 40


@pytest.mark.parametrize("spec", BAD, ids=[p.stem for p in BAD])
def test_bad_spec_fails_cleanly(spec, tmp_path, capsys):
    m = re.match(r"# expect: (\d+) (.+)", spec.read_text().splitlines()[0])
    assert m, f"{spec.name}: first line must be '# expect: CODE KEYPATH'"
    code, path = int(m.group(1)), m.group(2).strip()
    pwned = Path("/tmp/hocp_pwned")
    pwned.unlink(missing_ok=True)
    for cmd in (["validate", str(spec)], ["run", str(spec), "--out", str(tmp_path / "out"), "--quiet"]):
        rc = main(cmd)
        err = capsys.readouterr().err
        assert rc == code, (cmd, err)
        assert path in err, (path, err)
        assert "Traceback" not in err and err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()
    assert not pwned.exists()
