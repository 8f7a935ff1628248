"""CITATION.cff is valid Citation File Format 1.2.0 (its required keys, and those of each
reference), names the paper, and agrees with pyproject.toml on the version and the licence."""

from __future__ import annotations

import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _cff() -> dict:
    data = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert isinstance(data, dict)
    return data


def _person_or_entity(a: dict) -> bool:
    return isinstance(a, dict) and (bool(a.get("name")) or bool(a.get("family-names")))


def test_citation_has_the_required_keys_and_the_project_version_and_licence():
    cff = _cff()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    for key in ("cff-version", "message", "title", "authors"):       # required by the 1.2.0 schema
        assert cff.get(key), key
    assert cff["cff-version"] == "1.2.0"
    assert cff["type"] == "software"
    assert all(_person_or_entity(a) for a in cff["authors"])
    assert str(cff["version"]) == project["version"]
    assert cff["license"] == project["license"] == "BSD-3-Clause"
    assert (ROOT / "LICENSE").read_text().startswith("BSD 3-Clause License")


def test_citation_names_the_paper():
    refs = _cff()["references"]
    for ref in refs:
        for key in ("type", "title", "authors"):                     # required of every reference
            assert ref.get(key), key
        assert all(_person_or_entity(a) for a in ref["authors"])
    paper = refs[0]
    assert paper["type"] == "conference-paper"
    assert paper["title"] == "Autonomous Exploration Under Uncertainty via Graph Convolutional Networks"
    assert [(a["given-names"], a["family-names"]) for a in paper["authors"]] == [
        ("Fanfei", "Chen"), ("Jinkun", "Wang"), ("Tixiao", "Shan"), ("Brendan", "Englot")]
    assert paper["year"] == 2019 and "ISRR 2019" in paper["conference"]["name"]
