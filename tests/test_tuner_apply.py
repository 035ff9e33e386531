"""--apply: tuned parameters written into a scenario's [controller] table, everything else kept."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from services.tuner.apply import ApplyError, apply_params, toml_float

SCENARIO = """# lab scenario
name = "lab"

[controller]
# class-K function alpha(h) = p h^q
alpha_p = 3  # default from the thesis
alpha_q = 1.0
w_v = 200.0

[sim]
dt_s = 0.01
"""


def test_updates_existing_and_adds_missing_keys(tmp_path: Path) -> None:
    f = tmp_path / "lab.toml"
    f.write_text(SCENARIO)
    params = {"alpha_p": 6.7612345678901234, "alpha_q": 1.03, "clf_eps": 0.5}
    apply_params(f, params)
    doc = tomllib.loads(f.read_text())
    assert doc["controller"] == {"alpha_p": 6.7612345678901234, "alpha_q": 1.03, "w_v": 200.0, "clf_eps": 0.5}
    assert doc["sim"] == {"dt_s": 0.01} and doc["name"] == "lab"
    text = f.read_text()
    assert "# class-K function alpha(h) = p h^q" in text and "# default from the thesis" in text
    # the new key is inside [controller], before [sim]
    assert text.index("clf_eps") < text.index("[sim]")


def test_creates_table_and_file(tmp_path: Path) -> None:
    f = tmp_path / "new.toml"
    apply_params(f, {"alpha_p": 5.5})
    assert tomllib.loads(f.read_text()) == {"controller": {"alpha_p": 5.5}}
    g = tmp_path / "other.toml"
    g.write_text("[sim]\ndt_s = 0.02\n")
    apply_params(g, {"alpha_q": 0.7})
    assert tomllib.loads(g.read_text()) == {"sim": {"dt_s": 0.02}, "controller": {"alpha_q": 0.7}}


def test_refuses_what_it_cannot_edit_and_leaves_file_alone(tmp_path: Path) -> None:
    f = tmp_path / "dotted.toml"
    original = "controller.alpha_p = 3.0\n"
    f.write_text(original)
    with pytest.raises(ApplyError, match=r"dotted.toml: \[controller\] is not a plain table.*alpha_p = 6.0"):
        apply_params(f, {"alpha_p": 6.0})
    assert f.read_text() == original
    f.write_text("controller = 3\n")
    with pytest.raises(ApplyError, match="'controller' is not a table"):
        apply_params(f, {"alpha_p": 6.0})
    f.write_text("[controller\n")
    with pytest.raises(ApplyError, match="invalid TOML"):
        apply_params(f, {"alpha_p": 6.0})


def test_float_literals_round_trip() -> None:
    for x in (3.0, 1e-05, 1.0e16, 0.1 + 0.2, -2.5, float("inf")):
        assert tomllib.loads(f"v = {toml_float(x)}")["v"] == x
