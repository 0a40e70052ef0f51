"""gdna eval generation end to end on the tiny dev model and a two-person synth set (a CI smoke run)."""

from __future__ import annotations

import json
import math

import pytest
from cli_helpers import assert_one_line_error, run

from gdna_cli.data.synth import SynthConfig, synthesize

ROW_KEYS = {"shapes", "spread_x1e3", "spread_ratio", "mmd_cd_x1e3", "cov_cd_percent", "one_nna_cd_percent"}


@pytest.fixture(scope="module")
def people(tmp_path_factory, body):
    out = tmp_path_factory.mktemp("heldout") / "data"
    synthesize(out, subjects=2, poses_per_subject=1, seed=5, workers=1, config=SynthConfig(voxel=0.012), progress=False)
    return out


def test_eval_generation_writes_the_json_table_and_contact_sheet(dev_model_file, people, tmp_path):
    out = tmp_path / "eval"
    # The held-out set doubles as the "training set": the reference row then compares a set with itself.
    code, text = run("eval", "generation", people, "--model", dev_model_file, "--count", 2, "--out", out,
                     "--resolution", 32, "--size", 64, "--train-data", people)
    assert code == 0, text
    assert "MMD-CD" in text and "generation.json" in text
    doc = json.loads((out / "generation.json").read_text())
    assert ROW_KEYS <= set(doc["samples"]) and ROW_KEYS <= set(doc["train"])
    assert doc["samples"]["shapes"] == 2 and doc["heldout"]["shapes"] == 2 and doc["prior"] == "pca"
    for row in (doc["samples"], doc["train"]):
        assert all(math.isfinite(row[k]) for k in ROW_KEYS)
        assert 0 <= row["cov_cd_percent"] <= 100 and 0 <= row["one_nna_cd_percent"] <= 100
    assert doc["heldout"]["spread_x1e3"] > 0
    # A set against itself (other surface points): every person covered by its copy, about the same spread.
    train = doc["train"]
    assert train["cov_cd_percent"] == 100 and train["one_nna_cd_percent"] == 0
    assert train["spread_ratio"] == pytest.approx(1, rel=0.2) and train["mmd_cd_x1e3"] < doc["heldout"]["spread_x1e3"]
    assert (out / "contact_sheet.png").stat().st_size > 0 and doc["contact_sheet"] == "contact_sheet.png"
    from PIL import Image

    assert Image.open(out / "contact_sheet.png").size[0] > 3 * 64  # held-out person and two samples


def test_eval_generation_with_the_code_mixture_prior(dev_model_file, people, tmp_path):
    out = tmp_path / "eval"
    code, text = run("eval", "generation", people, "--model", dev_model_file, "--count", 2, "--out", out,
                     "--resolution", 32, "--no-render", "--prior", "mixture", "--truncation", 1.0)
    assert code == 0, text
    doc = json.loads((out / "generation.json").read_text())
    assert doc["prior"] == "mixture" and doc["truncation"] == 1.0
    assert all(math.isfinite(doc["samples"][k]) for k in ROW_KEYS)


def test_eval_generation_bad_input_is_one_line(dev_model_file, people, tmp_path):
    out = tmp_path / "eval"
    base = ("eval", "generation", people, "--model", dev_model_file, "--out", out)
    assert_one_line_error(*run(*base, "--count", 1), "--count 1")
    assert_one_line_error(*run("eval", "generation", tmp_path, "--model", dev_model_file, "--out", out, "--count", 2),
                          "no GT canonical meshes")
    assert_one_line_error(*run(*base, "--count", 2, "--prior", "flat"), "--prior")
    assert_one_line_error(*run(*base, "--count", 2, "--resolution", 100), "power of two")
    assert_one_line_error(*run(*base, "--count", 2, "--train-data", people, "--train-count", -1), "--train-count -1")
    assert not out.exists()


def test_the_reference_row_takes_as_many_training_people_as_asked():
    """first_people: the first n in order, all for 0 or n >= len; fewer than 2 is an error."""
    import numpy as np

    from gdna_cli.errors import GdnaError
    from gdna_cli.evaluate.generation_command import PeopleSet, first_people

    people = PeopleSet([f"s{k}" for k in range(5)], [np.full((3, 3), k) for k in range(5)], [np.zeros((1, 3))] * 5)
    three = first_people(people, 3)
    assert three.names == ["s0", "s1", "s2"] and [int(v[0, 0]) for v in three.vertices] == [0, 1, 2]
    assert first_people(people, 0) is people and first_people(people, 9) is people
    with pytest.raises(GdnaError, match="at least 2"):
        first_people(people, 1)
