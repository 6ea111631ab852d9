"""README's measured figures come from result files: every generated block equals what its results
give (a figure edited by hand fails here), and no measured-looking figure is typed outside a block."""

from __future__ import annotations

import re

import pytest

from conftest import REPO
from monoprior.evaluation.result_tables import RENDERERS, block_names, loose_figures, render_blocks
from monoprior.evaluation.results import load_results

README = REPO / "README.md"


@pytest.fixture(scope="module")
def results():
    return load_results(REPO / "results")


def test_readme_blocks_are_generated_from_results(results):
    text = README.read_text(encoding="utf-8")
    names = block_names(text)
    assert names and len(names) == len(set(names)), names
    assert set(names) <= set(RENDERERS), set(names) - set(RENDERERS)
    assert render_blocks(text, results) == text, "README.md differs from results/: run python scripts/update_readme.py"


def test_a_hand_edited_figure_is_caught(results):
    text = README.read_text(encoding="utf-8")
    m = re.search(r"<!-- results:weights -->\n.*?(\d)", text, re.S)
    assert m, "no figure in the weights block"
    i = m.start(1)
    edited = text[:i] + str((int(text[i]) + 1) % 10) + text[i + 1:]
    assert render_blocks(edited, results) == text != edited


def test_no_measured_figure_outside_the_generated_blocks():
    assert loose_figures(README.read_text(encoding="utf-8")) == []
    assert loose_figures("AbsRel 0.069 here") and not loose_figures("torch 2.13.0, Python 3.10+, `0.069`, 0.5-10 m")
