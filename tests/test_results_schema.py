"""results.json has one written schema (experiment/results_schema.json), versioned in the run
marker; the runs of the suite validate against it."""

import copy
import json

import jsonschema
import pytest

from skylight_jax.core import files
from skylight_jax.experiment import outputs

SCHEMA = outputs.results_schema()


def validate(summary: dict) -> None:
    """Validates a results summary as results.json holds it (JSON types)."""
    jsonschema.validate(json.loads(json.dumps(files._jsonable(summary))), SCHEMA)


def test_schema_is_valid_and_its_version_is_the_markers():
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    assert SCHEMA["$id"] == files.RESULTS_SCHEMA


def test_the_tiny_run_validates_and_the_run_marker_names_the_version(tiny_results, tmp_path):
    validate(tiny_results.summary)
    out = outputs.write_run(tiny_results, tmp_path / "run")
    marker = files.read_json(out / files.MARKER)
    assert marker["results_schema"] == files.RESULTS_SCHEMA
    jsonschema.validate(files.read_json(out / "results.json"), SCHEMA)


@pytest.mark.parametrize("break_it, where", [
    (lambda s: s["scenarios"]["combined"].__setitem__("coverage", 1.5), "coverage"),
    (lambda s: s["scenarios"]["rover"].pop("path_length_m"), "path_length_m"),
    (lambda s: s.__setitem__("unknown_key", 1), "unknown_key"),
    (lambda s: s["plan"].__setitem__("mode", "sideways"), "sideways"),
    (lambda s: s["paths"].pop("planned"), "planned"),
])
def test_the_schema_refuses_what_it_does_not_describe(tiny_results, break_it, where):
    bad = json.loads(json.dumps(files._jsonable(tiny_results.summary)))
    break_it(bad)
    with pytest.raises(jsonschema.ValidationError, match=where):
        jsonschema.validate(copy.deepcopy(bad), SCHEMA)
