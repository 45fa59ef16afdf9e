"""The JSON Schema shipped in the package accepts every bundled and test spec, rejects
structural errors, and agrees with the loader on them."""
import json
from importlib import resources
from pathlib import Path

import jsonschema
import pytest
import yaml

from hocp.spec import load_study

ROOT = Path(__file__).resolve().parents[2]
GOOD = sorted((ROOT / "problems").glob("*.yaml")) + sorted((ROOT / "tests" / "specs" / "good").glob("*.yaml"))
SCHEMA = json.loads(resources.files("hocp.spec").joinpath("schema.json").read_text())


@pytest.mark.parametrize("spec", GOOD, ids=[p.stem for p in GOOD])
def test_good_specs_match_schema_and_load(spec):
    jsonschema.validate(yaml.safe_load(spec.read_text()), SCHEMA)
    load_study(spec)


@pytest.mark.parametrize("name", ["03_unknown_top_key", "04_missing_plant", "11_steps_zero", "12_dt_negative",
                                  "20_cost_unknown_key", "35_unknown_controller", "38_noise_negative",
                                  "40_lowlevel_form", "48_integrator", "49_outputs_flag_type"])
def test_schema_rejects_structural_errors(name):
    doc = yaml.safe_load((ROOT / "tests" / "specs" / "bad" / f"{name}.yaml").read_text())
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(doc, SCHEMA)
