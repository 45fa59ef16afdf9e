"""Paper studies run from specs (small sizes here; the full runs are in docs/reproduction.md)."""
import json
from pathlib import Path

import numpy as np

from hocp.cli import main

ROOT = Path(__file__).resolve().parent.parent


def test_fig4_small_study_orders_methods_as_the_paper(tmp_path, capsys):
    """Section 5.1: all methods coincide at n = 2; the hierarchical method has the lowest
    energy and the lowest noise-induced error once there is redundancy."""
    out = tmp_path / "f4"
    code = main(["run", str(ROOT / "problems" / "fig4_manipulators.yaml"), "--out", str(out), "--quiet",
                 "--set", "study.samples=3000", "--set", "study.ns=[2, 3, 6]"])
    assert code == 0, capsys.readouterr().err
    s = json.loads((out / "summary.json").read_text())["study"]
    e, err = s["energy"], s["accel_error"]
    vals2 = [e[m]["2"] for m in e]
    np.testing.assert_allclose(vals2, vals2[0], rtol=1e-6)
    for n in ("3", "6"):
        assert s["ranking"][n][0] == "hierarchical"
        assert min(err, key=lambda m: err[m][n]) == "hierarchical"
        # dynamic methods beat the kinematic ones
        assert max(e["hierarchical"][n], e["operational_space"][n]) < min(
            e["moore_penrose"][n], e["dynamically_consistent"][n], e["impedance"][n])
    assert (out / "fig4.png").exists()


def test_study_spec_errors_have_key_paths(tmp_path, capsys):
    spec = tmp_path / "s.yaml"
    spec.write_text("study: {type: fig4_manipulators, ns: [1, 2]}\n")
    assert main(["validate", str(spec)]) == 2 and "study.ns" in capsys.readouterr().err
    spec.write_text("study: {type: fig4_manipulators, samples: many}\n")
    assert main(["validate", str(spec)]) == 2 and "study.samples" in capsys.readouterr().err
    spec.write_text("study: {type: fig4_manipulators, colour: red}\n")
    assert main(["validate", str(spec)]) == 2 and "study.colour" in capsys.readouterr().err
    spec.write_text("study: {type: fig99}\n")
    assert main(["validate", str(spec)]) == 2 and "study.type" in capsys.readouterr().err
